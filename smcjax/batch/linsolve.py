"""Small dense linear solves for one draw, without LAPACK (vmap over draws).

The Rosenbrock stages (:mod:`smcjax.batch.rosenbrock`) solve W k = r with the same per-draw
matrix W = I/(hγ) − J_dd for all s stages of a step.  Three ways are provided (``SOLVERS``):

* ``"inverse"`` (default): :func:`gauss_jordan_inverse` — Gauss–Jordan elimination with partial
  pivoting on the augmented [W | I], written with whole-array operations and a Python loop over
  the n pivot columns (static slices, one-hot row exchanges, rank-1 updates), then each stage
  solve is the product W⁻¹ r as a multiply and a row sum.  Under ``jax.vmap`` every operation is
  elementwise over the draw axis (the pivot row, which differs per draw, is selected with
  ``where`` masks rather than gathered); 2n³ multiply-adds per factorisation, n² per solve;
  O(n) traced operations, so it compiles in seconds.
* ``"unrolled"``: :func:`lu_factor`/:func:`lu_solve` — LU with partial pivoting as unrolled
  scalar arithmetic (n³/3 multiply-adds, ~n³ selects): O(n³) traced scalar operations.  For
  n = 15 XLA:CPU had not finished compiling the Rosenbrock kernel built on it after 23 minutes
  (measured, load ≈ 10 on this 2-core machine), so it is only for small n.
* ``"lapack"``: ``jax.scipy.linalg.lu_factor``/``lu_solve`` (batched LAPACK getrf/getrs on
  CPU).  Batched LAPACK calls inside a loop deadlocked on this 2-core machine with two host
  devices (benchmarks/README.md), hence not the default.

Measured (``python benchmarks/adaptive.py --linsolve --draws 64 1024 --repeats 2``, load ≈ 4):
one factorisation + 8 solves of (N, 15, 15) take 1.16 / 18.8 ms (``"inverse"``) against
0.44 / 6.6 ms (``"lapack"``) at N = 64 / 1024; inside the Rodas5P kernel (triple pendulum, 1 s,
``benchmarks/adaptive.py``) the whole run is 0.025 vs 0.026 s at 8 draws and 0.133 vs 0.119 s at
64 draws — the solve is a small part of a step, so the elementwise default costs ≤ 10 %.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: W up to this size is eliminated with the n pivot steps unrolled (the paper's systems: d = 15 for
#: the triple pendulum); larger W in a ``lax.fori_loop`` over the pivots, so the traced program
#: does not grow with n (issue 20: the 4-joint arm's W is 20 × 20)
UNROLLED_PIVOTS = 15


def gauss_jordan_inverse(a):
    """W⁻¹ of one square (n, n) matrix by Gauss–Jordan elimination with partial pivoting.

    A zero pivot gives inf/NaN entries (the caller's error norm then rejects the step).
    """
    n = a.shape[0]
    m = jnp.concatenate([a, jnp.eye(n, dtype=a.dtype)], axis=1)  # [W | I], (n, 2n)
    rows = jnp.arange(n)

    def step(k, m):
        """Pivot column k (a loop index: dynamic slices; the same arithmetic as the unrolled loop)."""
        col_k = jax.lax.dynamic_index_in_dim(m, k, axis=1, keepdims=False)
        col = jnp.where(rows >= k, jnp.abs(col_k), -1.0)
        p = jnp.argmax(col)  # the pivot row (>= k), per draw
        is_p = (rows == p)[:, None]
        row_p = jnp.sum(jnp.where(is_p, m, 0.0), axis=0)
        row_k = jax.lax.dynamic_index_in_dim(m, k, axis=0, keepdims=False)
        # exchange rows k and p
        m = jnp.where(is_p, row_k[None, :], m)
        m = jax.lax.dynamic_update_index_in_dim(m, row_p, k, axis=0)
        pivot_row = row_p / jax.lax.dynamic_index_in_dim(row_p, k, keepdims=False)
        factors = jnp.where(rows == k, 0.0, jax.lax.dynamic_index_in_dim(m, k, axis=1, keepdims=False))
        m = m - factors[:, None] * pivot_row[None, :]
        return jax.lax.dynamic_update_index_in_dim(m, pivot_row, k, axis=0)

    if n > UNROLLED_PIVOTS:
        return jax.lax.fori_loop(0, n, step, m)[:, n:]
    for k in range(n):
        col = jnp.where(rows >= k, jnp.abs(m[:, k]), -1.0)
        p = jnp.argmax(col)  # the pivot row (>= k), per draw
        is_p = (rows == p)[:, None]
        row_p = jnp.sum(jnp.where(is_p, m, 0.0), axis=0)
        row_k = m[k]
        # exchange rows k and p
        m = jnp.where(is_p, row_k[None, :], m)
        m = m.at[k].set(row_p)
        pivot_row = row_p / row_p[k]
        factors = jnp.where(rows == k, 0.0, m[:, k])
        m = m - factors[:, None] * pivot_row[None, :]
        m = m.at[k].set(pivot_row)
    return m[:, n:]


def apply_inverse(inv, b):
    """W⁻¹ b as a multiply and a row sum (no dot_general: elementwise under vmap)."""
    return jnp.sum(inv * b[None, :], axis=1)


def _rows(a) -> list[list]:
    n = a.shape[0]
    return [[a[i, j] for j in range(n)] for i in range(n)]


def lu_factor(a):
    """LU with partial pivoting of a square (n, n) array as unrolled scalar arithmetic.

    Returns ``(lu, swaps)`` as Python lists: ``lu[i][j]`` holds U on and above the diagonal and
    the multipliers of L (unit diagonal) below it; ``swaps[k]`` is the row (≥ k, a traced integer)
    exchanged with row k at step k.  O(n³) traced operations: for small n only.
    """
    m = _rows(a)
    n = len(m)
    swaps = []
    for k in range(n):
        p = jnp.asarray(k)
        best = jnp.abs(m[k][k])
        for i in range(k + 1, n):
            v = jnp.abs(m[i][k])
            better = v > best
            p = jnp.where(better, i, p)
            best = jnp.where(better, v, best)
        swaps.append(p)
        if k + 1 < n:
            row_k = list(m[k])
            new_k = list(m[k])
            for i in range(k + 1, n):
                sel = p == i
                for j in range(n):
                    new_k[j] = jnp.where(sel, m[i][j], new_k[j])
                    m[i][j] = jnp.where(sel, row_k[j], m[i][j])
            m[k] = new_k
        inv = 1.0 / m[k][k]
        for i in range(k + 1, n):
            lik = m[i][k] * inv
            m[i][k] = lik
            for j in range(k + 1, n):
                m[i][j] = m[i][j] - lik * m[k][j]
    return m, swaps


def lu_solve(factors, b):
    """x with A x = b from :func:`lu_factor`'s ``(lu, swaps)``; ``b``: an (n,) array."""
    m, swaps = factors
    n = len(m)
    x = [b[i] for i in range(n)]
    for k in range(n - 1):
        p, xk = swaps[k], x[k]
        for i in range(k + 1, n):
            sel = p == i
            x[k] = jnp.where(sel, x[i], x[k])
            x[i] = jnp.where(sel, xk, x[i])
    for i in range(n):  # forward substitution, unit diagonal
        for j in range(i):
            x[i] = x[i] - m[i][j] * x[j]
    for i in reversed(range(n)):  # back substitution
        for j in range(i + 1, n):
            x[i] = x[i] - m[i][j] * x[j]
        x[i] = x[i] / m[i][i]
    return jnp.stack(x)


def _lapack_factor(a):
    return jax.scipy.linalg.lu_factor(a)


def _lapack_solve(factors, b):
    return jax.scipy.linalg.lu_solve(factors, b)


#: name -> (factor(W), solve(factors, r))
SOLVERS = {
    "inverse": (gauss_jordan_inverse, apply_inverse),
    "unrolled": (lu_factor, lu_solve),
    "lapack": (_lapack_factor, _lapack_solve),
}


__all__ = ["SOLVERS", "UNROLLED_PIVOTS", "apply_inverse", "gauss_jordan_inverse", "lu_factor", "lu_solve"]
