"""The tracking problem: nominal model, uncertain actual system, requirements φ, initial state (Sect. 3)."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import is_concrete, require
from smcjax.errors import ConfigError
from smcjax.model.constraints import Constraint, check_constraint, check_constraint_values
from smcjax.model.mechanics import MechanicalSystem, check_mass_matrix, check_mass_matrix_value


class TrackingProblem(eqx.Module):
    """A nominal model, the actual (uncertain) system, the requirements φ and the initial state.

    The actual system starts from the same state as the nominal one unless ``qc0``/``qcd0`` are
    given.  Shapes, finiteness of the initial states and positive definiteness of both mass
    matrices are checked at construction (with concrete values): M(q₀), M_a(q_c0), A, b and φ at
    the initial state are evaluated in one compiled call (:func:`initial_values`, compiled once per
    problem structure, not once per operation) and checked with NumPy.

    ``size`` is the characteristic size of the generalised coordinates, in their units (the rod
    length for a pendulum's Cartesian coordinates, π for angles); the divergence test of
    :mod:`smcjax.closedloop.divergence` bounds the tracking error by a multiple of it.  ``None``:
    see :attr:`characteristic_size`.
    """

    nominal: MechanicalSystem
    actual: MechanicalSystem
    constraint: Constraint
    q0: Array = eqx.field(converter=jnp.asarray)
    qd0: Array = eqx.field(converter=jnp.asarray)
    qc0: Array | None = None
    qcd0: Array | None = None
    t0: float = eqx.field(static=True, default=0.0)
    size: float | None = eqx.field(static=True, default=None, converter=lambda v: None if v is None else float(v))

    def __check_init__(self):
        q0, qd0 = self.q0, self.qd0
        if q0.ndim != 1 or qd0.shape != q0.shape:
            raise ConfigError(
                f"TrackingProblem: q0 and qd0 must be vectors of the same length, got shapes "
                f"{q0.shape} and {qd0.shape}"
            )
        for name in ("qc0", "qcd0"):
            v = getattr(self, name)
            if v is not None and jnp.shape(v) != q0.shape:
                raise ConfigError(f"TrackingProblem: {name} must have shape {q0.shape}, got {jnp.shape(v)}")
        for name in ("q0", "qd0", "qc0", "qcd0"):  # before M(q0) and φ(q0) would be blamed for it
            require("TrackingProblem", name, getattr(self, name), lambda v: np.ones_like(v, bool),
                    "finite numbers")
        if self.size is not None:
            require("TrackingProblem", "size", self.size, lambda v: v > 0, "> 0 (coordinate units)")
        if all(isinstance(x, (np.ndarray, jax.Array)) and is_concrete(x) for x in (q0, qd0)):
            self._check_initial_values()

    def _check_initial_values(self) -> None:
        qc0 = self.actual_initial_state()[0]
        concrete = [all(is_concrete(x) for x in jax.tree_util.tree_leaves(part))
                    for part in (self.nominal, self.actual, self.constraint)]
        if all(concrete):
            try:
                values = initial_values(self.nominal, self.actual, self.constraint, self.q0, self.qd0, qc0, self.t0)
            except Exception:  # noqa: BLE001 - a model that cannot be traced: the eager checks below name it
                values = None
            if values is not None:
                M, Ma, A, b, phi = (np.asarray(v) for v in values)
                check_mass_matrix_value(M, self.q0, name="nominal system")
                check_mass_matrix_value(Ma, qc0, name="actual system")
                check_constraint_values(A, b, phi, self.n)
                return
        check_mass_matrix(self.nominal, self.q0, self.t0, name="nominal system")
        check_mass_matrix(self.actual, qc0, self.t0, name="actual system")
        if concrete[2]:
            check_constraint(self.constraint, self.q0, self.qd0, self.t0)

    @property
    def n(self) -> int:
        """Number of generalised coordinates."""
        return self.q0.shape[-1]

    @property
    def characteristic_size(self):
        """``size`` if given, else max(‖q₀‖∞, ‖q_c0‖∞, 1) (a guess for coordinates of order one or
        larger; give ``size`` for others)."""
        if self.size is not None:
            return self.size
        qc0 = self.actual_initial_state()[0]
        return jnp.maximum(jnp.maximum(jnp.max(jnp.abs(self.q0)), jnp.max(jnp.abs(qc0))), 1.0)

    def actual_initial_state(self):
        qc0 = self.q0 if self.qc0 is None else jnp.asarray(self.qc0)
        qcd0 = self.qd0 if self.qcd0 is None else jnp.asarray(self.qcd0)
        return qc0, qcd0


def _as_arrays(tree):
    """Python floats of a PyTree as 0-d arrays, so that the compiled check is reused across values."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x) if isinstance(x, float) else x, tree)


#: XLA options of the one compiled check: a few small evaluations, so compile time matters, not speed
CHECK_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


@functools.partial(eqx.filter_jit, compiler_options=CHECK_COMPILER_OPTIONS)
def _initial_values_jit(nominal, actual, constraint, q0, qd0, qc0, t0):
    A, b = constraint.matrices(q0, qd0, t0)
    return (nominal.mass_matrix(q0, t0), actual.mass_matrix(qc0, t0), A, b, constraint.residual(q0, qd0, t0))


def initial_values(nominal: MechanicalSystem, actual: MechanicalSystem, constraint: Constraint, q0, qd0, qc0,
                   t0: float = 0.0):
    """(M(q₀), M_a(q_c0), A, b, φ) at the initial state in one compiled call (TrackingProblem's checks).

    Compiled once per structure of the systems and the constraint (their Python floats are passed as
    arrays), so building many problems of one kind with other parameter values compiles nothing new.
    """
    return _initial_values_jit(*_as_arrays((nominal, actual, constraint)), jnp.asarray(q0), jnp.asarray(qd0),
                               jnp.asarray(qc0), t0)


__all__ = ["TrackingProblem", "initial_values"]
