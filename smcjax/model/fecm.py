"""The fundamental equation of constrained motion (Udwadia–Kalaba), Eqs. (5)-(8).

For ``A q̈ = b`` and the unconstrained acceleration ``a = M⁻¹ Q``, the control force that
enforces the constraint while minimising ``J = (q̈ − a)ᵀ M (q̈ − a)`` (Eq. (6)) is

    Q^c = Aᵀ (A M⁻¹ Aᵀ)⁺ (b − A a)                                     (Eq. (8))

and the constrained motion is ``q̈ = a + M⁻¹ Q^c`` (Eq. (7)).  The Moore–Penrose inverse keeps
Q^c finite when A loses rank (redundant or momentarily degenerate constraints); where A = 0 it
returns Q^c = 0.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from smcjax.model.constraints import Constraint
from smcjax.model.mechanics import MechanicalSystem


def symmetric_pinv(G: Float[Array, "p p"], rtol: float | None = None) -> Float[Array, "p p"]:
    """Moore–Penrose inverse of a symmetric PSD matrix (Eq. (8)'s ``(A M⁻¹ Aᵀ)⁺``).

    Singular values below ``rtol·σ_max`` are dropped (default: ``10·p·eps``, as NumPy/JAX).
    A 1×1 ``G`` uses the closed form ``1/g`` (0 where g = 0) with a gradient that stays finite.
    """
    if G.shape == (1, 1):
        g = G[0, 0]
        tol = (10 * jnp.finfo(G.dtype).eps if rtol is None else rtol) * jnp.abs(g)
        nonzero = jnp.abs(g) > jnp.maximum(tol, jnp.finfo(G.dtype).tiny)
        safe = jnp.where(nonzero, g, 1.0)
        return jnp.where(nonzero, 1.0 / safe, 0.0).reshape(1, 1)
    if G.shape == (2, 2):
        return _pinv_2x2(G, 20 * jnp.finfo(G.dtype).eps if rtol is None else rtol)
    return jnp.linalg.pinv(G, rtol=rtol, hermitian=True)


def _pinv_2x2(G, rtol):
    """The 2×2 case of :func:`symmetric_pinv` in closed form, without an eigendecomposition.

    With the symmetric part [[a, b], [b, c]] and its eigenvalues λ± = (a+c)/2 ± √(((a−c)/2)² + b²),
    the singular values are |λ±|; those ≤ ``rtol``·max|λ| are dropped (as ``jnp.linalg.pinv``):
    both kept → the inverse [[c, −b], [−b, a]] / (ac − b²); one (λ_k, the other λ_o) →
    v vᵀ/λ_k with v vᵀ = (G − λ_o I)/(λ_k − λ_o); none → 0.  (The eigenvector form needs
    atan2, cos and sin per evaluation: the only vector-math calls of the spherical pendulum's
    generated fixed step, none left with this form.)
    """
    a, c = G[0, 0], G[1, 1]
    b = 0.5 * (G[0, 1] + G[1, 0])
    half, d = 0.5 * (a + c), 0.5 * (a - c)
    r = jnp.sqrt(d * d + b * b)
    lk = jnp.where(half >= 0, half + r, half - r)  # the eigenvalue of largest modulus
    lo = jnp.where(half >= 0, half - r, half + r)
    cutoff = rtol * jnp.abs(lk)
    both = jnp.abs(lo) > cutoff
    one = ~both & (jnp.abs(lk) > cutoff)
    det = a * c - b * b
    inv = jnp.stack([jnp.stack([c, -b]), jnp.stack([-b, a])]) / jnp.where(both, det, 1.0)
    sym = jnp.stack([jnp.stack([a, b]), jnp.stack([b, c])])
    denom = jnp.where(one, lk * (lk - lo), 1.0)
    rank1 = (sym - lo * jnp.eye(2, dtype=G.dtype)) / denom
    return jnp.where(both, inv, jnp.where(one, rank1, jnp.zeros_like(G)))


def constraint_force(
    M_inv: Float[Array, "n n"],
    a: Float[Array, " n"],
    A: Float[Array, "p n"],
    b: Float[Array, " p"],
) -> Float[Array, " n"]:
    """Q^c = Aᵀ (A M⁻¹ Aᵀ)⁺ (b − A a)  (Eq. (8)); takes ``M⁻¹`` to avoid a second inversion."""
    G = A @ M_inv @ A.T
    return A.T @ (symmetric_pinv(G) @ (b - A @ a))


def constrained_acceleration(M_inv, a, A, b):
    """q̈ = a + M⁻¹ Aᵀ (A M⁻¹ Aᵀ)⁺ (b − A a)  (Eq. (7))."""
    return a + M_inv @ constraint_force(M_inv, a, A, b)


def reference_control_force(system: MechanicalSystem, constraint: Constraint, q, qd, t):
    """Q^c(t) of Eq. (8) for a nominal system at state (q, q̇, t), with A, b by autodiff."""
    M_inv = system.inverse_mass_matrix(q, t)
    a = M_inv @ system.forces(q, qd, t)
    A, b = constraint.matrices(q, qd, t)
    return constraint_force(M_inv, a, A, b)


def fecm_cost(M, qdd, a) -> Array:
    """J = (q̈ − a)ᵀ M (q̈ − a)  (Eq. (6)), the Gauss cost the FECM minimises."""
    d = qdd - a
    return d @ (M @ d)


__all__ = [
    "constrained_acceleration",
    "constraint_force",
    "fecm_cost",
    "reference_control_force",
    "symmetric_pinv",
]
