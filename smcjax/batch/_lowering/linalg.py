"""Small linear algebra of one draw's right-hand side as unrolled elementwise arithmetic.

Under ``jax.vmap`` over thousands of draws, XLA:CPU runs a per-draw 3×3 ``dot_general`` as a
batched matrix product and ``eigh``/``cholesky``/``triangular_solve`` as a loop of tiny LAPACK
calls (measured: the 2×2 ``eigh`` inside the pseudo-inverse of Eq. (8) alone made the spherical
pendulum's batched step ~4.7× slower).  :func:`lower_small_linalg` traces a per-draw function to
a jaxpr and re-evaluates it with those primitives replaced by unrolled scalar formulas (sums of
products, the closed-form symmetric 2×2 eigen-decomposition, unrolled Cholesky and triangular
substitution for n ≤ 4, a compare-swap for 2-element sorts).  After ``vmap`` every replaced op
is an elementwise op over the draw axis, which XLA fuses and vectorises.

Semantics are those of the original primitives up to round-off (different summation order);
larger operands, equations whose parameters are not exactly the ones a formula understands (a
JAX upgrade that adds or renames one) and every other primitive are bound unchanged.
``custom_jvp``/``custom_vjp`` calls are inlined (their primal is differentiated directly), so use
it for forward sweeps and check gradients against the unrewritten function.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch._lowering.trace import bind_unchanged, inlined_jaxpr, interpret, trace_flat

MAX_DOT_CONTRACTION = 8  # unroll dot_general when the contracted size is at most this
MAX_DOT_OUTPUT = 64  # ... and the per-draw output has at most this many elements
MAX_FACTOR_SIZE = 16  # Cholesky / triangular solve rewritten up to n×n (else bound unchanged)
#: up to this n the factorisations are unrolled scalar by scalar (O(n³) traced operations: the
#: paper's systems, n ≤ 3, exactly as before); above it they are written column by column with
#: whole-vector operations (O(n) traced operations, still elementwise under vmap, no LAPACK)
MAX_SCALAR_FACTOR = 3
#: a dot_general with more multiply-adds than this (per draw and batch entry: free × free ×
#: contracted) is not unrolled into scalar sums but written as one broadcast multiply and one sum
#: over the contracted axis — still elementwise under vmap (no batched GEMM), and O(1) traced
#: operations instead of O(n³): unrolled, the closed loop's n×n products made the Rodas5P sweep
#: program grow ~n³ (issue 20; benchmarks/compile_scaling.py).  27 keeps the paper's systems
#: (n ≤ 3: a 3×3 product is 27 multiply-adds) exactly as before
MAX_UNROLLED_MACS = 27


def _shape(eqn, i=0):
    return eqn.invars[i].aval.shape


def _real(eqn, i=0):
    return not jnp.issubdtype(eqn.invars[i].aval.dtype, jnp.complexfloating)


# --- dot_general ---------------------------------------------------------------------------------

def _dot_dims(eqn):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    return tuple(tuple(int(i) for i in d) for d in (lc, rc, lb, rb))


def _dot_supported(eqn):
    lc = _dot_dims(eqn)[0]
    csize = math.prod(_shape(eqn, 0)[i] for i in lc)
    return csize <= MAX_DOT_CONTRACTION and math.prod(eqn.outvars[0].aval.shape) <= MAX_DOT_OUTPUT


def _dot_general(eqn, x, y, vector=False):
    """out[b, i, j] = Σ_k x[b, i, k] y[b, j, k], one scalar sum of products per output element
    (``vector`` or more than :data:`MAX_UNROLLED_MACS` multiply-adds: one broadcast multiply and
    one sum over k)."""
    lc, rc, lb, rb = _dot_dims(eqn)
    out_aval = eqn.outvars[0].aval
    csize = math.prod(x.shape[i] for i in lc)
    lf = tuple(i for i in range(x.ndim) if i not in lc and i not in lb)
    rf = tuple(i for i in range(y.ndim) if i not in rc and i not in rb)
    nb = math.prod(x.shape[i] for i in lb)
    nl, nr = math.prod(x.shape[i] for i in lf), math.prod(y.shape[i] for i in rf)
    dtype = out_aval.dtype
    if csize == 0 or math.prod(out_aval.shape) == 0:
        return [jnp.zeros(out_aval.shape, dtype)]
    xt = jnp.transpose(x, lb + lf + lc).reshape((nb, nl, csize)).astype(dtype)
    yt = jnp.transpose(y, rb + rf + rc).reshape((nb, nr, csize)).astype(dtype)
    if vector or nl * nr * csize > MAX_UNROLLED_MACS:
        # one multiply and one sum (O(1) operations; the same products, summed by XLA)
        out = jnp.sum(xt[:, :, None, :] * yt[:, None, :, :], axis=-1)
        return [out.reshape(out_aval.shape)]
    # fully scalarised: after vmap each term is one elementwise op over the draw axis; each scalar of
    # x and y is sliced once and reused by every product it enters (the same products and sums)
    xs = [[[xt[b, i, k] for k in range(csize)] for i in range(nl)] for b in range(nb)]
    ys = [[[yt[b, j, k] for k in range(csize)] for j in range(nr)] for b in range(nb)]
    out = []
    for b in range(nb):
        for i in range(nl):
            for j in range(nr):
                acc = xs[b][i][0] * ys[b][j][0]
                for k in range(1, csize):
                    acc = acc + xs[b][i][k] * ys[b][j][k]
                out.append(acc)
    return [jnp.stack(out).reshape(out_aval.shape)]


# --- eigh, sort ----------------------------------------------------------------------------------

def _eigh_supported(eqn):
    p, shape = eqn.params, _shape(eqn)
    return (len(shape) == 2 and shape[-1] <= 2 and _real(eqn) and p["sort_eigenvalues"]
            and p.get("subset_by_index") in (None, (0, shape[-1])))


def _eigh(eqn, x):
    """Closed form: λ± = (a+c)/2 ± √(((a−c)/2)² + b²), v₊ = (cos θ, sin θ), θ = ½ atan2(2b, a−c)."""
    if x.shape[-1] == 1:
        return [jnp.ones_like(x), x[0]]
    a, c = x[0, 0], x[1, 1]
    b = x[1, 0] if eqn.params["lower"] else x[0, 1]
    half = 0.5 * (a + c)
    d = 0.5 * (a - c)
    r2 = d * d + b * b
    r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)) * (r2 > 0)
    theta = 0.5 * jnp.arctan2(2 * b, jnp.where(r2 > 0, a - c, 1.0))
    cs, sn = jnp.cos(theta), jnp.sin(theta)
    v = jnp.stack([jnp.stack([-sn, cs]), jnp.stack([cs, sn])])  # columns: v₋, v₊ (ascending)
    w = jnp.stack([half - r, half + r])
    return [v.astype(x.dtype), w.astype(x.dtype)]


def _sort_supported(eqn):
    shape = _shape(eqn)
    return eqn.params["num_keys"] == 1 and len(shape) == 1 and shape[0] == 2


def _sort(eqn, *ops):
    """Compare-swap of two elements (stable; NaN sorts last, as ``lax.sort``)."""
    k = ops[0]
    nan0, nan1 = jnp.isnan(k[0]), jnp.isnan(k[1])
    swap = (k[1] < k[0]) | (nan0 & ~nan1)
    return [jnp.stack([jnp.where(swap, o[1], o[0]), jnp.where(swap, o[0], o[1])]) for o in ops]


# --- cholesky, triangular_solve ------------------------------------------------------------------

def _factor_supported(eqn):
    shape = _shape(eqn)
    return len(shape) == 2 and shape[-1] <= MAX_FACTOR_SIZE and _real(eqn)


def _cholesky_columns(x):
    """L Lᵀ = x column by column with whole-vector operations (n steps of O(1) operations):
    L[:, j] = (x[:, j] − L Lᵀ[j]ᵀ masked to rows ≥ j) / √(...)_jj, the columns > j still zero."""
    n = x.shape[-1]
    rows = jnp.arange(n)
    L = jnp.zeros_like(x)
    ok = jnp.ones((), bool)
    for j in range(n):
        # s_i = x[i, j] − Σ_{k<j} L[i, k] L[j, k] (columns ≥ j of L are still zero)
        s = x[:, j] - jnp.sum(L * L[j][None, :], axis=1)
        d = s[j]
        ok = ok & (d > 0)
        r = jnp.sqrt(d)
        col = jnp.where(rows == j, r, jnp.where(rows > j, s / r, 0.0))
        L = L.at[:, j].set(col)
    return [jnp.where(ok, L, jnp.where(rows[:, None] >= rows[None, :], jnp.nan, 0.0)).astype(x.dtype)]


def _cholesky(eqn, x, vector=False):
    """Unrolled L Lᵀ = x (lower triangle); not positive definite: all NaN, as LAPACK's
    (``vector`` or n > :data:`MAX_SCALAR_FACTOR`: column by column, :func:`_cholesky_columns`)."""
    n = x.shape[-1]
    if vector or n > MAX_SCALAR_FACTOR:
        return _cholesky_columns(x)
    L = [[None] * n for _ in range(n)]
    zero = jnp.zeros((), x.dtype)
    ok = jnp.ones((), bool)
    for j in range(n):
        s = x[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        ok = ok & (s > 0)
        L[j][j] = jnp.sqrt(s)
        for i in range(j + 1, n):
            t = x[i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t / L[j][j]
    nan = jnp.full((), jnp.nan, x.dtype)
    rows = [jnp.stack([jnp.where(ok, L[i][j], nan) if j <= i else zero for j in range(n)])
            for i in range(n)]
    return [jnp.stack(rows)]


def _triangular_supported(eqn):
    return _factor_supported(eqn) and len(_shape(eqn, 1)) == 2


def _triangular_solve(eqn, a, b, vector=False):
    """Forward/back substitution of op(A) X = B (or X op(A) = B), reading one triangle of A."""
    p = eqn.params
    m = a.shape[-1]
    lower, A, B = p["lower"], a, b
    if p["transpose_a"]:
        A, lower = A.T, not lower
    if not p["left_side"]:  # X A = B  <=>  Aᵀ Xᵀ = Bᵀ
        A, lower, B = A.T, not lower, B.T
    if vector or m > MAX_SCALAR_FACTOR:
        # row by row with whole-row operations: X[i] = (B[i] − Σ_j A[i, j] X[j]) / A[i, i] over
        # the rows j already solved (the others of X are still zero), O(m) traced operations
        X = jnp.zeros(B.shape, jnp.result_type(A, B))
        tri = np.tril(np.ones((m, m), bool), -1) if lower else np.triu(np.ones((m, m), bool), 1)
        Am = jnp.where(tri, A, 0.0)
        for i in (range(m) if lower else range(m - 1, -1, -1)):
            acc = B[i] - jnp.sum(Am[i].reshape((m,) + (1,) * (B.ndim - 1)) * X, axis=0)
            X = X.at[i].set(acc if p["unit_diagonal"] else acc / A[i, i])
        return [(X if p["left_side"] else X.T).astype(b.dtype)]
    x = [None] * m
    for i in (range(m) if lower else range(m - 1, -1, -1)):
        acc = B[i]
        for j in (range(i) if lower else range(i + 1, m)):
            acc = acc - A[i, j] * x[j]
        x[i] = acc if p["unit_diagonal"] else acc / A[i, i]
    X = jnp.stack(x)
    return [(X if p["left_side"] else X.T).astype(b.dtype)]


# --- the rule table ------------------------------------------------------------------------------

class Rule(NamedTuple):
    """An elementwise formula for one primitive and when it applies."""

    formula: Callable  # (eqn, *per-draw operands) -> list of outputs
    supported: Callable  # (eqn) -> bool, from the operand avals and the parameters
    required: frozenset  # parameters the formula reads
    known: frozenset  # every parameter it understands (reads, or may ignore: precision, ...)


def _rule(formula, supported, required, ignored=()):
    return Rule(formula, supported, frozenset(required), frozenset(required) | frozenset(ignored))


RULES = {
    "dot_general": _rule(_dot_general, _dot_supported, ["dimension_numbers"],
                         ["precision", "preferred_element_type", "out_sharding"]),
    "eigh": _rule(_eigh, _eigh_supported, ["lower", "sort_eigenvalues"],
                  ["subset_by_index", "algorithm"]),
    "sort": _rule(_sort, _sort_supported, ["dimension", "num_keys"], ["is_stable"]),
    "cholesky": _rule(_cholesky, _factor_supported, []),
    "triangular_solve": _rule(_triangular_solve, _triangular_supported,
                              ["left_side", "lower", "transpose_a", "unit_diagonal"], ["conjugate_a"]),
}


def linalg_rule(eqn) -> Rule | None:
    """The rule that rewrites ``eqn``, or ``None`` (bind it unchanged): the primitive has a rule,
    its parameters are exactly ones the rule knows, and its operands are small enough."""
    rule = RULES.get(eqn.primitive.name)
    if rule is None:
        return None
    names = set(eqn.params)
    if not (rule.required <= names <= rule.known) or not rule.supported(eqn):
        return None
    return rule


#: the rules with a whole-vector form (``lower_small_linalg(..., vector=True)``)
VECTOR_FORMS = frozenset({"dot_general", "cholesky", "triangular_solve"})


def _lower_equation(eqn, invals, vector=False):
    inner = inlined_jaxpr(eqn)
    if inner is not None:
        return interpret(inner.jaxpr, inner.consts, invals,
                         lambda e, v: _lower_equation(e, v, vector))
    rule = linalg_rule(eqn)
    if rule is not None:
        if vector and eqn.primitive.name in VECTOR_FORMS:
            return rule.formula(eqn, *invals, vector=True)
        return rule.formula(eqn, *invals)
    return bind_unchanged(eqn, invals)


def lower_small_linalg(fun: Callable, *, vector: bool = False) -> Callable:
    """``fun`` with its small ``dot_general``/``eigh``/``cholesky``/``triangular_solve``/``sort``
    evaluated as unrolled elementwise arithmetic (see the module docstring).

    ``vector``: write every ``dot_general`` as one broadcast multiply and one sum, and the
    factorisations column by column with whole-vector operations, instead of scalar by scalar —
    still elementwise under ``vmap`` (no batched GEMM or LAPACK call), with O(1) traced
    operations per product instead of one per multiply-add (the scalar form made the closed
    loop's program ~6x the plain one: issue 20, benchmarks/compile_scaling.py).
    Non-array arguments are static.  Call it inside ``jax.vmap`` (per-draw shapes).
    """

    def wrapped(*args):
        closed, flat, out_shape = trace_flat(fun, args)
        out = interpret(closed.jaxpr, closed.consts, flat,
                        lambda e, v: _lower_equation(e, v, vector))
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped
