"""Trajectory requirements φ = 0 as constraints, stabilised, with A and b by autodiff.

Eq. (3) states the requirements; Eq. (4) is their differentiated form ``A q̈ = b``.  Because the
initial state need not satisfy φ = 0, the paper replaces φ = 0 by the stabilised forms

* holonomic φ(q, t):        φ̈ + α φ̇ + β φ = 0   (Eq. (10))  →  A q̈ = b − α φ̇ − β φ  (Eq. (12a))
* nonholonomic φ(q, q̇, t):  φ̇ + α φ = 0          (Eq. (11))  →  A q̈ = b − α φ         (Eq. (12b))

Here ``A`` and ``b`` are never derived by hand: with φ̇ = (∂φ/∂q) q̇ + ∂φ/∂t,

* holonomic:     A = ∂φ̇/∂q̇ = ∂φ/∂q,   b = −[(∂φ̇/∂q) q̇ + ∂φ̇/∂t]
* nonholonomic:  A = ∂φ/∂q̇,            b = −[(∂φ/∂q) q̇ + ∂φ/∂t]

The gains α, β may be numbers, length-p vectors (the diagonals of Eq. (10)'s matrices) or
functions ``gain(q, q̇, t, A)`` of the state, such as the triple pendulum's α = 0.1‖A‖².
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from smcjax._validation import require
from smcjax.errors import ConfigError

Gain = Any  # float | Array | Callable[[q, qd, t, A], Array]


def _eval_gain(gain: Gain, q, qd, t, A) -> Array:
    if callable(gain):
        return jnp.asarray(gain(q, qd, t, A))
    return jnp.asarray(gain)


def _check_gain(owner: str, name: str, gain: Gain) -> None:
    if not callable(gain):
        require(owner, name, gain, lambda g: g > 0, "> 0 (Eqs. (10)-(11))")


class Constraint(eqx.Module):
    """A set of p trajectory requirements and their stabilised second-order form (Eq. (12))."""

    @abc.abstractmethod
    def residual(self, q, qd, t) -> Float[Array, " p"]:
        """φ(q, q̇, t) of Eq. (9): zero when the requirement is met."""

    @abc.abstractmethod
    def matrices(self, q, qd, t) -> tuple[Float[Array, "p n"], Float[Array, " p"]]:
        """``(A, b)`` of the stabilised constraint equation ``A q̈ = b`` (Eqs. (12a)/(12b))."""

    @property
    @abc.abstractmethod
    def is_holonomic(self) -> tuple[bool, ...]:
        """One flag per constraint object (holonomic or not), in stacking order."""


def _as_vector(x) -> Array:
    return jnp.atleast_1d(jnp.asarray(x))


class HolonomicConstraint(Constraint):
    """φ(q, t) = 0, stabilised by Eq. (10) with gains α, β > 0.

    ``phi`` is a plain function ``phi(q, t) -> (p,)`` (or any callable PyTree, e.g. an
    ``eqx.Module`` whose fields are parameters).
    """

    phi: Callable[[Array, Array], Array]
    alpha: Gain = 1.0
    beta: Gain = 1.0

    def __check_init__(self):
        _check_gain("HolonomicConstraint", "alpha", self.alpha)
        _check_gain("HolonomicConstraint", "beta", self.beta)

    def residual(self, q, qd, t):
        return _as_vector(self.phi(q, t))

    def rate(self, q, qd, t):
        """φ̇ = (∂φ/∂q) q̇ + ∂φ/∂t."""
        t = jnp.asarray(t, dtype=q.dtype)
        _, phid = jax.jvp(lambda q_, t_: self.residual(q_, qd, t_), (q, t), (qd, jnp.ones_like(t)))
        return phid

    def matrices(self, q, qd, t):
        t = jnp.asarray(t, dtype=q.dtype)
        phi = self.residual(q, qd, t)
        phid = self.rate(q, qd, t)
        A = jax.jacfwd(self.rate, argnums=1)(q, qd, t)  # ∂φ̇/∂q̇ = ∂φ/∂q
        _, phidd0 = jax.jvp(lambda q_, t_: self.rate(q_, qd, t_), (q, t), (qd, jnp.ones_like(t)))
        alpha = _eval_gain(self.alpha, q, qd, t, A)
        beta = _eval_gain(self.beta, q, qd, t, A)
        b = -phidd0 - alpha * phid - beta * phi  # Eq. (12a)
        return A, b

    @property
    def is_holonomic(self):
        return (True,)


class NonholonomicConstraint(Constraint):
    """φ(q, q̇, t) = 0, stabilised by Eq. (11) with gain α > 0.

    ``phi`` is a plain function ``phi(q, qd, t) -> (p,)``.
    """

    phi: Callable[[Array, Array, Array], Array]
    alpha: Gain = 1.0

    def __check_init__(self):
        _check_gain("NonholonomicConstraint", "alpha", self.alpha)

    def residual(self, q, qd, t):
        return _as_vector(self.phi(q, qd, t))

    def matrices(self, q, qd, t):
        t = jnp.asarray(t, dtype=q.dtype)
        phi = self.residual(q, qd, t)
        A = jax.jacfwd(self.residual, argnums=1)(q, qd, t)  # ∂φ/∂q̇
        _, phid0 = jax.jvp(lambda q_, t_: self.residual(q_, qd, t_), (q, t), (qd, jnp.ones_like(t)))
        alpha = _eval_gain(self.alpha, q, qd, t, A)
        b = -phid0 - alpha * phi  # Eq. (12b)
        return A, b

    @property
    def is_holonomic(self):
        return (False,)


class ConstraintSet(Constraint):
    """Several constraints (holonomic and nonholonomic mixed), stacked row-wise."""

    constraints: tuple[Constraint, ...]

    def __init__(self, constraints: Sequence[Constraint]):
        self.constraints = tuple(constraints)
        if not self.constraints:
            raise ConfigError("ConstraintSet: need at least one constraint")

    def residual(self, q, qd, t):
        return jnp.concatenate([c.residual(q, qd, t) for c in self.constraints])

    def matrices(self, q, qd, t):
        parts = [c.matrices(q, qd, t) for c in self.constraints]
        return jnp.concatenate([A for A, _ in parts]), jnp.concatenate([b for _, b in parts])

    @property
    def is_holonomic(self):
        return tuple(f for c in self.constraints for f in c.is_holonomic)


def check_constraint(constraint: Constraint, q: ArrayLike, qd: ArrayLike, t: ArrayLike = 0.0) -> int:
    """Evaluate ``constraint`` once at a concrete state; return p.  Raises a clear error if A, b
    have inconsistent shapes or are not finite."""
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    A, b = constraint.matrices(q, qd, t)
    phi = constraint.residual(q, qd, t)
    return check_constraint_values(A, b, phi, q.shape[-1])


def check_constraint_values(A, b, phi, n: int) -> int:
    """The checks of :func:`check_constraint` on already evaluated A, b, φ (NumPy only); return p."""
    A, b, phi = np.asarray(A), np.asarray(b), np.asarray(phi)
    if A.ndim != 2 or A.shape[1] != n or b.shape != (A.shape[0],) or phi.shape != b.shape:
        raise ConfigError(
            f"constraint: inconsistent shapes A {A.shape}, b {b.shape}, φ {phi.shape} for n = {n}"
        )
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        raise ConfigError("constraint: A or b is not finite at the initial state")
    return int(A.shape[0])
