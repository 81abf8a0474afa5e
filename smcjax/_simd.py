"""Rewrite the small linear algebra of one draw's right-hand side into elementwise arithmetic.

Under ``jax.vmap`` over thousands of draws, XLA:CPU runs a per-draw 3×3 ``dot_general`` as a
batched matrix product and ``eigh``/``cholesky``/``triangular_solve`` as a loop of tiny LAPACK
calls (measured: the 2×2 ``eigh`` inside the pseudo-inverse of Eq. (8) alone made the spherical
pendulum's batched step ~4.7× slower).  :func:`lower_small_linalg` traces a per-draw function to
a jaxpr and re-evaluates it with those primitives replaced by unrolled scalar formulas (sums of
products, the closed-form symmetric 2×2 eigen-decomposition, unrolled Cholesky and triangular
substitution for n ≤ 4, a compare-swap for 2-element sorts).  After ``vmap`` every replaced op
is an elementwise op over the draw axis, which XLA fuses and vectorises.

Semantics are those of the original primitives up to round-off (different summation order);
larger operands and every other primitive are bound unchanged.  ``custom_jvp``/``custom_vjp``
calls are inlined (their primal is differentiated directly), so use it for forward sweeps and
check gradients against the unrewritten function.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax._src import core as _core

MAX_DOT_CONTRACTION = 8  # unroll dot_general when the contracted size is at most this
MAX_DOT_OUTPUT = 64  # ... and the per-draw output has at most this many elements
MAX_FACTOR_SIZE = 4  # unrolled Cholesky / triangular solve up to n×n


def _dot_general(eqn, x, y):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lc, rc, lb, rb = (tuple(int(i) for i in d) for d in (lc, rc, lb, rb))
    out_aval = eqn.outvars[0].aval
    csize = math.prod(x.shape[i] for i in lc)
    if csize > MAX_DOT_CONTRACTION or math.prod(out_aval.shape) > MAX_DOT_OUTPUT:
        return None
    lf = [i for i in range(x.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(y.ndim) if i not in rc and i not in rb]
    bshape = tuple(x.shape[i] for i in lb)
    lfs = tuple(x.shape[i] for i in lf)
    rfs = tuple(y.shape[i] for i in rf)
    dtype = out_aval.dtype
    xt = jnp.transpose(x, lb + tuple(lf) + lc).reshape(bshape + (math.prod(lfs), csize))
    yt = jnp.transpose(y, rb + tuple(rf) + rc).reshape(bshape + (math.prod(rfs), csize))
    xt, yt = xt.astype(dtype), yt.astype(dtype)
    # fully scalarised: every output element is Σ_k x_ik y_jk of per-draw scalars, so after vmap
    # each term is one elementwise op over the draw axis
    nb, nl, nr = math.prod(bshape), math.prod(lfs), math.prod(rfs)
    xt = xt.reshape((nb, nl, csize))
    yt = yt.reshape((nb, nr, csize))
    out = []
    for b in range(nb):
        for i in range(nl):
            for j in range(nr):
                acc = jnp.zeros((), dtype)
                for k in range(csize):
                    term = xt[b, i, k] * yt[b, j, k]
                    acc = term if k == 0 else acc + term
                out.append(acc)
    if not out:
        return [jnp.zeros(out_aval.shape, dtype)]
    return [jnp.stack(out).reshape(out_aval.shape)]


def _eigh(eqn, x):
    p = eqn.params
    if x.ndim != 2 or x.shape[-1] > 2 or jnp.iscomplexobj(x) or p.get("subset_by_index") not in (
        None, (0, x.shape[-1]),
    ) or not p.get("sort_eigenvalues", True):
        return None
    if x.shape[-1] == 1:
        return [jnp.ones_like(x), x[0]]
    a, c = x[0, 0], x[1, 1]
    b = x[1, 0] if p.get("lower", True) else x[0, 1]
    # closed form: λ± = (a+c)/2 ± √(((a−c)/2)² + b²), v₊ = (cos θ, sin θ), θ = ½ atan2(2b, a−c)
    half = 0.5 * (a + c)
    d = 0.5 * (a - c)
    r2 = d * d + b * b
    r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)) * (r2 > 0)
    theta = 0.5 * jnp.arctan2(2 * b, jnp.where(r2 > 0, a - c, 1.0))
    cs, sn = jnp.cos(theta), jnp.sin(theta)
    v = jnp.stack([jnp.stack([-sn, cs]), jnp.stack([cs, sn])])  # columns: v₋, v₊ (ascending)
    w = jnp.stack([half - r, half + r])
    return [v.astype(x.dtype), w.astype(x.dtype)]


def _sort(eqn, *ops):
    p = eqn.params
    dim = p["dimension"]
    if p["num_keys"] != 1 or ops[0].shape[dim] != 2 or ops[0].ndim != 1:
        return None
    k = ops[0]
    nan0, nan1 = jnp.isnan(k[0]), jnp.isnan(k[1])
    swap = (k[1] < k[0]) | (nan0 & ~nan1)  # lax.sort orders NaN last
    return [jnp.stack([jnp.where(swap, o[1], o[0]), jnp.where(swap, o[0], o[1])]) for o in ops]


def _cholesky(eqn, x):
    n = x.shape[-1]
    if x.ndim != 2 or n > MAX_FACTOR_SIZE or jnp.iscomplexobj(x):
        return None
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
    # not positive definite: the whole lower triangle is NaN, as jax's LAPACK-based cholesky
    nan = jnp.full((), jnp.nan, x.dtype)
    rows = [jnp.stack([jnp.where(ok, L[i][j], nan) if j <= i else zero for j in range(n)])
            for i in range(n)]
    return [jnp.stack(rows)]


def _triangular_solve(eqn, a, b):
    p = eqn.params
    m = a.shape[-1]
    if a.ndim != 2 or b.ndim != 2 or m > MAX_FACTOR_SIZE or jnp.iscomplexobj(a):
        return None
    lower = p["lower"]
    A = a
    if p["transpose_a"]:
        A, lower = A.T, not lower
    B = b
    if not p["left_side"]:  # X A = B  <=>  Aᵀ Xᵀ = Bᵀ
        A, lower, B = A.T, not lower, B.T
    unit = p["unit_diagonal"]
    order = range(m) if lower else range(m - 1, -1, -1)
    x = [None] * m
    for i in order:
        acc = B[i]
        deps = range(i) if lower else range(i + 1, m)
        for j in deps:
            acc = acc - A[i, j] * x[j]
        x[i] = acc if unit else acc / A[i, i]
    X = jnp.stack(x)
    if not p["left_side"]:
        X = X.T
    return [X.astype(b.dtype)]


def _inline(eqn, *invals, key):
    closed = eqn.params[key]
    return _eval(closed.jaxpr, closed.consts, *invals)


_RULES = {
    "dot_general": _dot_general,
    "eigh": _eigh,
    "sort": _sort,
    "cholesky": _cholesky,
    "triangular_solve": _triangular_solve,
    "pjit": lambda eqn, *x: _inline(eqn, *x, key="jaxpr"),
    "jit": lambda eqn, *x: _inline(eqn, *x, key="jaxpr"),
    "closed_call": lambda eqn, *x: _inline(eqn, *x, key="call_jaxpr"),
    "custom_jvp_call": lambda eqn, *x: _inline(eqn, *x, key="call_jaxpr"),
    "custom_vjp_call": lambda eqn, *x: _inline(eqn, *x, key="call_jaxpr"),
}


def _eval(jaxpr, consts, *args):
    env = {}

    def read(v):
        return v.val if isinstance(v, _core.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = c
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        rule = _RULES.get(eqn.primitive.name)
        outs = None
        if rule is not None:
            try:
                outs = rule(eqn, *invals)
            except KeyError:  # a primitive whose parameters changed: bind it unchanged
                outs = None
        if outs is None:
            params = eqn.primitive.get_bind_params(eqn.params)  # as jax.core.eval_jaxpr
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*invals, **params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, o in zip(eqn.outvars, outs, strict=True):
            if not isinstance(v, _core.DropVar):
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


def lower_small_linalg(fun):
    """``fun`` with its small ``dot_general``/``eigh``/``cholesky``/``triangular_solve``/``sort``
    evaluated as unrolled elementwise arithmetic (see the module docstring).

    Non-array arguments are static.  Call it inside ``jax.vmap`` (per-draw shapes).
    """

    def wrapped(*args):
        arrays, static = eqx.partition(args, eqx.is_array)
        flat, treedef = jax.tree_util.tree_flatten(arrays)

        def flat_fun(*leaves):
            return fun(*eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static))

        closed, out_shape = jax.make_jaxpr(flat_fun, return_shape=True)(*flat)
        out = _eval(closed.jaxpr, closed.consts, *flat)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped


__all__ = ["lower_small_linalg"]
