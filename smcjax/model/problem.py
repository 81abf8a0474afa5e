"""The tracking problem: nominal model, uncertain actual system, requirements φ, initial state (Sect. 3)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import is_concrete, require
from smcjax.errors import ConfigError
from smcjax.model.constraints import Constraint, check_constraint
from smcjax.model.mechanics import MechanicalSystem, check_mass_matrix


class TrackingProblem(eqx.Module):
    """A nominal model, the actual (uncertain) system, the requirements φ and the initial state.

    The actual system starts from the same state as the nominal one unless ``qc0``/``qcd0`` are
    given.  Shapes, finiteness of the initial states and positive definiteness of both mass
    matrices are checked at construction (with concrete values).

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
            check_mass_matrix(self.nominal, q0, self.t0, name="nominal system")
            check_mass_matrix(self.actual, self.actual_initial_state()[0], self.t0, name="actual system")
            if all(is_concrete(x) for x in jax.tree_util.tree_leaves(self.constraint)):
                check_constraint(self.constraint, q0, qd0, self.t0)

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


__all__ = ["TrackingProblem"]
