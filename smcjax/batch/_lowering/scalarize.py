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
import numpy as np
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


def _trace_flat(fun, args):
    """Trace ``fun(*args)`` (non-array leaves static) to a closed jaxpr over the flat array leaves:
    ``(closed_jaxpr, flat_leaves, out_shape)``."""
    arrays, static = eqx.partition(args, eqx.is_array)
    flat, treedef = jax.tree_util.tree_flatten(arrays)

    def flat_fun(*leaves):
        return fun(*eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static))

    closed, out_shape = jax.make_jaxpr(flat_fun, return_shape=True)(*flat)
    return closed, flat, out_shape


def lower_small_linalg(fun):
    """``fun`` with its small ``dot_general``/``eigh``/``cholesky``/``triangular_solve``/``sort``
    evaluated as unrolled elementwise arithmetic (see the module docstring).

    Non-array arguments are static.  Call it inside ``jax.vmap`` (per-draw shapes).
    """

    def wrapped(*args):
        closed, flat, out_shape = _trace_flat(fun, args)
        out = _eval(closed.jaxpr, closed.consts, *flat)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped




# ---------------------------------------------------------------------------------------------
# Full scalarisation: every per-draw array becomes an object array of per-draw scalars.
# ---------------------------------------------------------------------------------------------

_ELEMENTWISE = frozenset({
    "add", "sub", "mul", "div", "rem", "neg", "abs", "sign", "max", "min", "pow", "integer_pow",
    "sqrt", "rsqrt", "cbrt", "exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "asin",
    "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "logistic",
    "erf", "erfc", "erf_inv", "square", "floor", "ceil", "round", "is_finite", "nextafter",
    "eq", "ne", "lt", "le", "gt", "ge", "and", "or", "not", "xor", "select_n", "clamp",
    "convert_element_type", "copy", "copy_p", "stop_gradient", "real", "imag",
})
# data movement: the output elements are a fixed selection of the first operand's elements
_MOVEMENT = frozenset({
    "slice", "squeeze", "reshape", "broadcast_in_dim", "transpose", "rev", "expand_dims",
    "gather", "dynamic_slice", "split",
})
_MULTI_MOVEMENT = frozenset({"concatenate", "stack"})
_REDUCE = {"reduce_sum": "add", "reduce_max": "max", "reduce_min": "min", "reduce_prod": "mul",
           "reduce_and": "and", "reduce_or": "or"}
_LINALG_RULES = ("dot_general", "eigh", "sort", "cholesky", "triangular_solve")


def _is_concrete(e) -> bool:
    return not isinstance(e, _core.Tracer)


def _obj(x) -> np.ndarray:
    """An object array of the scalars of ``x`` (concrete values stay NumPy scalars)."""
    if isinstance(x, np.ndarray) and x.dtype == object:
        return x
    if _is_concrete(x):
        a = np.asarray(x)
        out = np.empty(a.shape, object)
        for idx in np.ndindex(a.shape):
            out[idx] = a[idx]
        return out
    out = np.empty(jnp.shape(x), object)
    for idx in np.ndindex(out.shape):
        out[idx] = x[idx]
    return out


def _materialise(o, dtype):
    """The jax array of an object array of scalars."""
    flat = [jnp.asarray(e, dtype) for e in o.reshape(-1)]
    if not flat:
        return jnp.zeros(o.shape, dtype)
    return jnp.stack(flat).reshape(o.shape)


def _concrete_array(o, dtype):
    return jnp.asarray(np.asarray(o.tolist(), dtype=dtype).reshape(o.shape))


def _index_select(prim, params, ops, in_avals):
    """Bind a movement primitive on index arrays (concretely) and pick the selected scalars."""
    with jax.ensure_compile_time_eval():
        idx = jnp.arange(ops[0].size, dtype=jnp.int32).reshape(ops[0].shape)
        rest = [_concrete_array(o, a.dtype) for o, a in zip(ops[1:], in_avals[1:], strict=True)]
        outs = prim.bind(idx, *rest, **params)
    outs = outs if prim.multiple_results else [outs]
    src = ops[0].reshape(-1)
    res = []
    for o in outs:
        o = np.asarray(o)
        r = np.empty(o.shape, object)
        for i in np.ndindex(o.shape):
            r[i] = src[int(o[i])]
        res.append(r)
    return res


def _bind_concrete(prim, params, ops, in_avals):
    with jax.ensure_compile_time_eval():
        vals = [_concrete_array(o, a.dtype) for o, a in zip(ops, in_avals, strict=True)]
        out = prim.bind(*vals, **params)
    outs = out if prim.multiple_results else [out]
    return [_obj(np.asarray(o)) for o in outs]


def _pack_list(xs, shape):
    o = np.empty(len(xs), object)
    for i, e in enumerate(xs):
        o[i] = e
    return o.reshape(shape)


def _scalar_eval(jaxpr, consts, *args):
    env = {}

    def read(v):
        if isinstance(v, _core.Literal):
            return _obj(np.asarray(v.val, dtype=v.aval.dtype))
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = _obj(c)
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = _obj(a)
    for eqn in jaxpr.eqns:
        ops = [read(v) for v in eqn.invars]
        outs = _scalar_eqn(eqn, ops)
        for v, o in zip(eqn.outvars, outs, strict=True):
            if not isinstance(v, _core.DropVar):
                env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _dt(e):
    return e.dtype if hasattr(e, "dtype") else np.asarray(e).dtype


def _const_is(e, v) -> bool:
    return _is_concrete(e) and np.ndim(e) == 0 and np.asarray(e) == v


def _fold(name, args, dtype):
    """Exact-constant shortcuts: x·0 = 0, 0/x = 0, x·1 = x/1 = x + 0 = x − 0 = x, 0 − x = −x.

    ``x·0 = 0`` and ``0/x = 0`` ignore a non-finite or zero x (IEEE gives NaN): they remove the
    structural zeros of small matrices (M = m I, ...) from the per-draw arithmetic.  A diverging
    draw still shows non-finite values in the entries that do depend on x.
    """
    if name == "mul":
        a, b = args
        if _const_is(a, 0) or _const_is(b, 0):
            return np.zeros((), dtype)[()]
        if _const_is(a, 1) and _dt(b) == dtype:
            return b
        if _const_is(b, 1) and _dt(a) == dtype:
            return a
    elif name == "div":
        a, b = args
        if _const_is(a, 0):
            return np.zeros((), dtype)[()]
        if _const_is(b, 1) and _dt(a) == dtype:
            return a
    elif name in ("add", "sub"):
        a, b = args
        if _const_is(b, 0) and _dt(a) == dtype:
            return a
        if name == "add" and _const_is(a, 0) and _dt(b) == dtype:
            return b
        if name == "sub" and _const_is(a, 0):
            return jax.lax.neg(b)
    elif name == "select_n" and _is_concrete(args[0]):
        return args[1 + int(np.asarray(args[0]))]
    return None


def _scalar_eqn(eqn, ops):
    prim, name = eqn.primitive, eqn.primitive.name
    params = eqn.params
    concrete = all(_is_concrete(e) for o in ops for e in o.reshape(-1))
    if name in ("pjit", "jit"):
        return _scalar_eval(params["jaxpr"].jaxpr, params["jaxpr"].consts, *ops)
    if name in ("closed_call", "custom_jvp_call", "custom_vjp_call"):
        c = params["call_jaxpr"]
        return _scalar_eval(c.jaxpr, c.consts, *ops)
    if name == "platform_index":
        plats = params["platforms"]
        i = next((j for j, p in enumerate(plats) if p is not None and "cpu" in p),
                 next((j for j, p in enumerate(plats) if p is None), len(plats)))
        return [_obj(np.asarray(i, np.int32))]
    if name == "cond":
        branches = params["branches"]
        index, rest = ops[0], ops[1:]
        if _is_concrete(index[()]):
            i = int(np.clip(int(index[()]), 0, len(branches) - 1))
            return _scalar_eval(branches[i].jaxpr, branches[i].consts, *rest)
        # a traced index stays a conditional, over the scalars
        in_avals = [v.aval for v in eqn.invars[1:]]
        flat = [jnp.asarray(e, a.dtype) for o, a in zip(rest, in_avals, strict=True)
                for e in o.reshape(-1)]
        out_avals = [v.aval for v in eqn.outvars]

        def branch(b):
            def f(*xs):
                objs, off = [], 0
                for o in rest:
                    objs.append(_pack_list(xs[off:off + o.size], o.shape))
                    off += o.size
                outs = _scalar_eval(b.jaxpr, b.consts, *objs)
                return [jnp.asarray(e, a.dtype) for o, a in zip(outs, out_avals, strict=True)
                        for e in o.reshape(-1)]
            return f

        vals = jax.lax.switch(index[()], [branch(b) for b in branches], *flat)
        res, off = [], 0
        for a in out_avals:
            m = math.prod(a.shape)
            res.append(_pack_list(vals[off:off + m], a.shape))
            off += m
        return res
    if name == "optimization_barrier":  # one barrier over all the scalars
        flat = [e for o in ops for e in o.reshape(-1)]
        vals = prim.bind(*[jnp.asarray(e, v.aval.dtype) for o, v in zip(ops, eqn.invars, strict=True)
                           for e in o.reshape(-1)], **params) if flat else []
        res, off = [], 0
        for o in ops:
            res.append(_pack_list(vals[off:off + o.size], o.shape))
            off += o.size
        return res
    if concrete and name not in ("pjit",):
        try:
            return _bind_concrete(prim, params, ops, [v.aval for v in eqn.invars])
        except Exception:  # noqa: BLE001 - fall through to the generic paths
            pass
    bparams = prim.get_bind_params(params) if hasattr(prim, "get_bind_params") else params
    if isinstance(bparams, tuple):
        bparams = bparams[-1]
    if name in _ELEMENTWISE:
        shape = np.broadcast_shapes(*[o.shape for o in ops])
        bs = [np.broadcast_to(o, shape) for o in ops]
        dtype = eqn.outvars[0].aval.dtype
        out = np.empty(shape, object)
        for idx in np.ndindex(shape):
            args = [b[idx] for b in bs]
            r = _fold(name, args, dtype)
            out[idx] = prim.bind(*args, **bparams) if r is None else r
        return [out]
    if name in _MOVEMENT and all(_is_concrete(e) for o in ops[1:] for e in o.reshape(-1)):
        try:
            return _index_select(prim, bparams, ops, [v.aval for v in eqn.invars])
        except Exception:  # noqa: BLE001
            pass
    if name in _MULTI_MOVEMENT:
        sizes = [o.size for o in ops]
        offs = np.cumsum([0] + sizes)
        with jax.ensure_compile_time_eval():
            idx = [jnp.arange(offs[i], offs[i + 1], dtype=jnp.int32).reshape(o.shape)
                   for i, o in enumerate(ops)]
            out = np.asarray(prim.bind(*idx, **bparams))
        src = np.concatenate([o.reshape(-1) for o in ops])
        r = np.empty(out.shape, object)
        for i in np.ndindex(out.shape):
            r[i] = src[int(out[i])]
        return [r]
    if name in _REDUCE:
        axes = tuple(params["axes"])
        o = ops[0]
        keep = [a for a in range(o.ndim) if a not in axes]
        t = np.transpose(o, keep + list(axes)).reshape(tuple(o.shape[a] for a in keep) + (-1,))
        op = {"add": jax.lax.add, "max": jax.lax.max, "min": jax.lax.min, "mul": jax.lax.mul,
              "and": jax.lax.bitwise_and, "or": jax.lax.bitwise_or}[_REDUCE[name]]
        r = np.empty(t.shape[:-1], object)
        for i in np.ndindex(r.shape):
            acc = t[i + (0,)]
            for j in range(1, t.shape[-1]):
                acc = op(acc, t[i + (j,)])
            r[i] = acc
        return [r]
    if name in _LINALG_RULES or name == "eigh":
        rule = _RULES[name]
        avals = [v.aval for v in eqn.invars]
        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in avals]
        try:
            closed = jax.make_jaxpr(lambda *xs: rule(eqn, *xs))(*specs)
        except Exception:  # noqa: BLE001
            closed = None
        if closed is not None and closed.out_avals is not None:
            try:
                return _scalar_eval(closed.jaxpr, closed.consts, *ops)
            except TypeError:  # the rule returned None: unsupported operand
                pass
    # fallback: materialise the operands, bind unchanged, split the results
    vals = [_materialise(o, v.aval.dtype) for o, v in zip(ops, eqn.invars, strict=True)]
    with eqn.ctx.manager:
        out = prim.bind(*vals, **bparams)
    outs = out if prim.multiple_results else [out]
    return [_obj(o) for o in outs]


def scalarize(fun):
    """``fun`` evaluated scalar by scalar: every per-draw array is split into its elements and
    every primitive is applied element by element (data movement resolved at trace time, small
    linear algebra unrolled as in :func:`lower_small_linalg`).

    Under ``jax.vmap`` each element is one vector over the draw axis, so the batched program has
    only elementwise operations on vectors of one shape (no slices, concatenations, transposes
    or small batched matrices), which XLA fuses into a few loops.  Inputs and outputs are
    pytrees of arrays.
    """

    def wrapped(*args):
        closed, flat, out_shape = _trace_flat(fun, args)
        out = _scalar_eval(closed.jaxpr, closed.consts, *flat)
        out_flat, out_tree = jax.tree_util.tree_flatten(out_shape)
        res = [_materialise(o, s.dtype) for o, s in zip(out, out_flat, strict=True)]
        return jax.tree_util.tree_unflatten(out_tree, res)

    return wrapped


__all__ = ["lower_small_linalg", "scalarize"]
