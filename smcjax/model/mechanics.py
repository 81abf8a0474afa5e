"""Unconstrained mechanical systems, Eqs. (1)-(2): M(q, t) q̈ = Q(q, q̇, t).

A system is an :class:`equinox.Module` whose array fields are its physical parameters, so a
batch of uncertain systems is just a system whose leaves carry a leading draw axis.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from smcjax._validation import is_concrete
from smcjax.errors import ConfigError

Vector = Float[Array, " n"]
Matrix = Float[Array, "n n"]


class MechanicalSystem(eqx.Module):
    """Abstract mechanical system: mass matrix ``M(q, t) > 0`` and given forces ``Q(q, q̇, t)``.

    Subclasses implement :meth:`mass_matrix` and :meth:`forces` (Eq. (1)); the unconstrained
    acceleration ``a = M⁻¹ Q`` of Eq. (2) follows.  Systems with a cheap inverse (e.g. diagonal
    ``M``) may override :meth:`inverse_mass_matrix`.
    """

    @abc.abstractmethod
    def mass_matrix(self, q: Vector, t: ArrayLike) -> Matrix:
        """``M(q, t)``, symmetric positive definite (Eq. (1))."""

    @abc.abstractmethod
    def forces(self, q: Vector, qd: Vector, t: ArrayLike) -> Vector:
        """The 'given' generalised force ``Q(q, q̇, t)`` (Eq. (1))."""

    def inverse_mass_matrix(self, q: Vector, t: ArrayLike) -> Matrix:
        """``M⁻¹(q, t)`` via a Cholesky factorisation."""
        return cholesky_inverse(self.mass_matrix(q, t))

    def mass_matrix_and_forces(self, q: Vector, qd: Vector, t: ArrayLike) -> tuple[Matrix, Vector]:
        """``(M(q, t), Q(q, q̇, t))`` of Eq. (1) together.

        Default: the two calls.  Systems whose M and Q share work (the kinematics of a robot)
        override it to compute that work once; the closed loop calls this, not the two methods.
        """
        return self.mass_matrix(q, t), self.forces(q, qd, t)

    def inverse_of_mass_matrix(self, M: Matrix, q: Vector, t: ArrayLike) -> Matrix:
        """``M⁻¹`` given ``M = M(q, t)`` already evaluated (no second evaluation of M).

        Cholesky inverse of ``M``, unless the class overrides :meth:`inverse_mass_matrix` (a cheap
        closed form, e.g. a diagonal ``M``): then that override is used, so both routes agree.
        """
        if type(self).inverse_mass_matrix is not MechanicalSystem.inverse_mass_matrix:
            return self.inverse_mass_matrix(q, t)
        return cholesky_inverse(M)

    def acceleration(self, q: Vector, qd: Vector, t: ArrayLike) -> Vector:
        """Unconstrained acceleration ``a = M⁻¹ Q`` (Eq. (2))."""
        return self.inverse_mass_matrix(q, t) @ self.forces(q, qd, t)


def cholesky_inverse(M: Matrix) -> Matrix:
    """``M⁻¹`` of a symmetric positive-definite ``M`` via its Cholesky factor."""
    n = M.shape[-1]
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(M), jnp.eye(n, dtype=M.dtype))


class LagrangianSystem(MechanicalSystem):
    """A system defined by a Lagrangian ``L(q, q̇, t, params)``; ``M`` and ``Q`` by autodiff.

    From Lagrange's equation d/dt(∂L/∂q̇) − ∂L/∂q = Q_nc:

    ``M = ∂²L/∂q̇²``  and  ``Q = ∂L/∂q − (∂²L/∂q̇∂q) q̇ − ∂²L/∂q̇∂t + Q_nc``,

    which is Eq. (1) with no hand derivation.  ``nonconservative_forces(q, q̇, t, params)``
    (optional) adds e.g. drag.  ``params`` is any PyTree of arrays (the uncertain parameters).
    """

    lagrangian: Callable[..., Any]
    params: Any
    nonconservative_forces: Callable[..., Any] | None = None

    def _momentum(self, q, qd, t):
        return jax.grad(self.lagrangian, argnums=1)(q, qd, t, self.params)

    def mass_matrix(self, q, t):
        # ∂²L/∂q̇² does not depend on q̇ for mechanical Lagrangians; evaluate at q̇ = 0.
        qd0 = jnp.zeros_like(q)
        return jax.jacfwd(self._momentum, argnums=1)(q, qd0, t)

    def forces(self, q, qd, t):
        t = jnp.asarray(t, dtype=q.dtype)
        dL_dq = jax.grad(self.lagrangian, argnums=0)(q, qd, t, self.params)
        # (∂p/∂q) q̇ + ∂p/∂t with p = ∂L/∂q̇, holding q̇ fixed.
        _, dp = jax.jvp(lambda q_, t_: self._momentum(q_, qd, t_), (q, t), (qd, jnp.ones_like(t)))
        Q = dL_dq - dp
        if self.nonconservative_forces is not None:
            Q = Q + self.nonconservative_forces(q, qd, t, self.params)
        return Q


def check_mass_matrix(system: MechanicalSystem, q: ArrayLike, t: ArrayLike = 0.0, name="system"):
    """Raise ``ValueError`` unless ``M(q, t)`` is a finite, symmetric, positive-definite n×n matrix.

    Skipped (returns silently) when the inputs are traced, so it is safe inside jit/vmap.
    """
    q = jnp.asarray(q)
    if not (is_concrete(q) and all(is_concrete(x) for x in jax.tree_util.tree_leaves(system))):
        return
    check_mass_matrix_value(np.asarray(system.mass_matrix(q, t)), q, name)


def check_mass_matrix_value(M: np.ndarray, q: ArrayLike, name="system") -> None:
    """The checks of :func:`check_mass_matrix` on an already evaluated ``M = M(q, t)`` (NumPy only)."""
    M = np.asarray(M)
    n = np.shape(q)[-1]
    if M.shape != (n, n):
        raise ConfigError(f"{name}: mass_matrix(q) has shape {M.shape}, expected ({n}, {n}) for q of length {n}")
    if not np.all(np.isfinite(M)):
        raise ConfigError(f"{name}: mass_matrix(q) is not finite at q = {np.asarray(q)}")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ConfigError(f"{name}: mass_matrix(q) is not symmetric at q = {np.asarray(q)}")
    lam_min = np.linalg.eigvalsh(M).min()
    if not lam_min > 0:
        raise ConfigError(
            f"{name}: mass_matrix(q) must be positive definite (Eq. (1), M > 0); "
            f"its smallest eigenvalue is {lam_min:.3g} at q = {np.asarray(q)}"
        )
