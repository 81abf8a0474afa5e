"""Full scalarisation: every per-draw array becomes an object array of per-draw scalars.

:func:`evaluate_scalar` interprets a per-draw jaxpr with each array held as a NumPy object
array of its scalars (0-d tracers, or NumPy scalars where the value is known at trace time) and
applies every primitive element by element: elementwise ops per element (with the exact-constant
shortcuts of :func:`_fold`), data movement resolved at trace time (:mod:`.movement`), reductions
as chains of binary ops, small linear algebra through the formulas of :mod:`.linalg`, ``cond``
with a traced index as one ``lax.switch`` over the scalars.  Anything else is bound unchanged on
the re-assembled arrays.  Under ``jax.vmap`` each scalar is one vector over the draw axis, so the
batched program holds only elementwise operations on vectors of one shape.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch._lowering.linalg import RULES, linalg_rule
from smcjax.batch._lowering.movement import (
    MOVEMENT,
    MULTI_MOVEMENT,
    UPDATES,
    concrete_array,
    join_elements,
    select_elements,
    update_elements,
    update_indices,
)
from smcjax.batch._lowering.trace import (
    bind_primitive,
    bind_unchanged,
    cond_branches,
    inlined_jaxpr,
    interpret,
    is_concrete,
    platform_branch,
    trace_flat,
)

#: primitives applied element by element (operands broadcast as NumPy object arrays)
ELEMENTWISE = frozenset({
    "add", "sub", "mul", "div", "rem", "neg", "abs", "sign", "max", "min", "pow", "integer_pow",
    "sqrt", "rsqrt", "cbrt", "exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "asin",
    "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "logistic",
    "erf", "erfc", "erf_inv", "square", "floor", "ceil", "round", "is_finite", "nextafter",
    "eq", "ne", "lt", "le", "gt", "ge", "and", "or", "not", "xor", "select_n", "clamp",
    "convert_element_type", "copy", "copy_p", "real", "imag",
    "add_any",  # forward mode's tangent accumulation (jacfwd of a per-draw function)
})
#: reductions over ``axes``, as chains of this binary op
REDUCTIONS = {
    "reduce_sum": jax.lax.add, "reduce_max": jax.lax.max, "reduce_min": jax.lax.min,
    "reduce_prod": jax.lax.mul, "reduce_and": jax.lax.bitwise_and, "reduce_or": jax.lax.bitwise_or,
}
#: pure jax.lax primitives evaluated at trace time when every operand is known then
FOLDABLE = (ELEMENTWISE | MOVEMENT | MULTI_MOVEMENT | frozenset(REDUCTIONS) | frozenset(RULES)
            | frozenset({"iota", "argmax", "argmin"}))


def scalar_objects(x) -> np.ndarray:
    """An object array of the scalars of ``x`` (known values stay NumPy scalars)."""
    if isinstance(x, np.ndarray) and x.dtype == object:
        return x
    a = np.asarray(x) if is_concrete(x) else x
    out = np.empty(jnp.shape(a), object)
    for idx in np.ndindex(out.shape):
        out[idx] = a[idx]
    return out


def pack_scalars(scalars: Sequence, shape: tuple) -> np.ndarray:
    """An object array of ``shape`` holding ``scalars`` (row-major)."""
    out = np.empty(len(scalars), object)
    for i, e in enumerate(scalars):
        out[i] = e
    return out.reshape(shape)


def materialise(o: np.ndarray, dtype) -> jax.Array:
    """The jax array of an object array of scalars."""
    flat = [jnp.asarray(e, dtype) for e in o.reshape(-1)]
    if not flat:
        return jnp.zeros(o.shape, dtype)
    return jnp.stack(flat).reshape(o.shape)


def _flat(ops, avals) -> list:
    return [jnp.asarray(e, a.dtype) for o, a in zip(ops, avals, strict=True) for e in o.reshape(-1)]


def _unflat(vals, shapes) -> list[np.ndarray]:
    res, off = [], 0
    for shape in shapes:
        m = math.prod(shape)
        res.append(pack_scalars(vals[off:off + m], shape))
        off += m
    return res


# --- structural primitives -----------------------------------------------------------------------

def _cond(eqn, ops, loops=False):
    """A known index picks its branch; a traced one stays one ``lax.switch`` over the scalars."""
    branches = cond_branches(eqn)
    index, rest = ops[0][()], ops[1:]
    if is_concrete(index):
        b = branches[int(np.clip(int(index), 0, len(branches) - 1))]
        return evaluate_scalar(b.jaxpr, b.consts, *rest, loops=loops)
    out_avals = [v.aval for v in eqn.outvars]

    def branch(b):
        def f(*xs):
            outs = evaluate_scalar(b.jaxpr, b.consts, *_unflat(xs, [o.shape for o in rest]), loops=loops)
            return _flat(outs, out_avals)
        return f

    vals = jax.lax.switch(index, [branch(b) for b in branches],
                          *_flat(rest, [v.aval for v in eqn.invars[1:]]))
    return _unflat(vals, [a.shape for a in out_avals])


def _scan(eqn, ops):
    """``lax.scan`` kept a loop, its body evaluated scalar by scalar: the carry as scalars, each
    element of the per-iteration slice of ``xs`` (and ``ys``) as an (L,) array of its iterations
    (what :func:`smcjax.batch._native` emits as a C loop)."""
    prm = eqn.params
    body, nc, ncar, length = prm["jaxpr"], prm["num_consts"], prm["num_carry"], prm["length"]
    consts, init, xs = ops[:nc], ops[nc:nc + ncar], ops[nc + ncar:]
    avals = [v.aval for v in eqn.invars]
    c_avals, x_avals = avals[nc:nc + ncar], avals[nc + ncar:]
    y_avals = [v.aval for v in eqn.outvars[ncar:]]
    cols = []
    for o, a in zip(xs, x_avals, strict=True):
        for idx in np.ndindex(a.shape[1:]):
            col = [o[(i,) + idx] for i in range(length)]
            cols.append(np.asarray(col, a.dtype) if all(is_concrete(e) for e in col)
                        else jnp.stack([jnp.asarray(e, a.dtype) for e in col]))
    x_shapes = [a.shape[1:] for a in x_avals]
    y_elem = [jax.core.ShapedArray(a.shape[1:], a.dtype) for a in y_avals]

    def step(carry, x):
        c = _unflat(list(carry), [a.shape for a in c_avals])
        outs = evaluate_scalar(body.jaxpr, body.consts, *consts, *c, *_unflat(list(x), x_shapes), loops=True)
        return _flat(outs[:ncar], c_avals), _flat(outs[ncar:], y_elem)

    carry, ys = jax.lax.scan(step, _flat(init, c_avals), cols, length=length, reverse=prm["reverse"])
    res = _unflat(list(carry), [a.shape for a in c_avals])
    k = 0
    for a in y_avals:
        arr = np.empty(a.shape, object)
        for idx in np.ndindex(a.shape[1:]):
            for i in range(length):
                arr[(i,) + idx] = jax.lax.index_in_dim(ys[k], i, keepdims=False)
            k += 1
        res.append(arr)
    return res


def _dynamic_update(eqn, ops):
    """``lax.dynamic_update_slice`` at traced start indices: each element a select over the
    starts that would cover it (starts clamped so that the update fits, as XLA)."""
    operand, update, starts = ops[0], ops[1], [o[()] for o in ops[2:]]
    out = operand.copy()
    ranges = [range(n - u + 1) if not is_concrete(st) else [int(np.clip(int(st), 0, n - u))]
              for n, u, st in zip(operand.shape, update.shape, starts, strict=True)]
    idx_dt = [eqn.invars[2 + d].aval.dtype for d in range(operand.ndim)]
    clamped = [st if is_concrete(st) else jax.lax.clamp(np.zeros((), dt)[()], st, np.asarray(n - u, dt)[()])
               for st, n, u, dt in zip(starts, operand.shape, update.shape, idx_dt, strict=True)]
    dt = eqn.outvars[0].aval.dtype
    for combo in itertools.product(*ranges):
        test = None
        for d, (c, st) in enumerate(zip(combo, clamped, strict=True)):
            if not is_concrete(st):
                eq = jax.lax.eq(st, np.asarray(c, idx_dt[d])[()])
                test = eq if test is None else jax.lax.bitwise_and(test, eq)
        for pos in np.ndindex(update.shape):
            at = tuple(c + p for c, p in zip(combo, pos, strict=True))
            out[at] = jax.lax.select(test, jnp.asarray(update[pos], dt), jnp.asarray(out[at], dt))
    return [out]


def _optimization_barrier(eqn, ops):
    """One barrier over all the scalars."""
    flat = _flat(ops, [v.aval for v in eqn.invars])
    vals = bind_primitive(eqn, *flat) if flat else []
    return _unflat(vals, [o.shape for o in ops])


def _platform_index(eqn, ops):
    i = platform_branch(eqn)
    return None if i is None else [scalar_objects(np.asarray(i, np.int32))]


_STRUCTURAL = {"optimization_barrier": _optimization_barrier,
               "platform_index": _platform_index}


# --- arithmetic ----------------------------------------------------------------------------------

def _dtype(e):
    return e.dtype if hasattr(e, "dtype") else np.asarray(e).dtype


def _const_is(e, v) -> bool:
    return is_concrete(e) and np.ndim(e) == 0 and np.asarray(e) == v


def _fold(name, args, dtype):
    """Exact-constant shortcuts: x·0 = 0, 0/x = 0, x·1 = x/1 = x + 0 = x − 0 = x, 0 − x = −x.

    ``x·0 = 0`` and ``0/x = 0`` ignore a non-finite or zero x (IEEE gives NaN): they remove the
    structural zeros of small matrices (M = m I, ...) from the per-draw arithmetic.  A diverging
    draw still shows non-finite values in the entries that do depend on x.
    """
    if name == "add_any":
        name = "add"
    if name in ("mul", "div", "add", "sub"):
        a, b = args
    if name == "mul":
        if _const_is(a, 0) or _const_is(b, 0):
            return np.zeros((), dtype)[()]
        if _const_is(a, 1) and _dtype(b) == dtype:
            return b
        if _const_is(b, 1) and _dtype(a) == dtype:
            return a
    elif name == "div":
        if _const_is(a, 0):
            return np.zeros((), dtype)[()]
        if _const_is(b, 1) and _dtype(a) == dtype:
            return a
    elif name in ("add", "sub"):
        if _const_is(b, 0) and _dtype(a) == dtype:
            return a
        if name == "add" and _const_is(a, 0) and _dtype(b) == dtype:
            return b
        if name == "sub" and _const_is(a, 0):
            return jax.lax.neg(b)
    elif name == "select_n" and is_concrete(args[0]):
        return args[1 + int(np.asarray(args[0]))]
    return None


def _elementwise(eqn, ops):
    name, dtype = eqn.primitive.name, eqn.outvars[0].aval.dtype
    shape = np.broadcast_shapes(*[o.shape for o in ops])
    bs = [np.broadcast_to(o, shape) for o in ops]
    out = np.empty(shape, object)
    for idx in np.ndindex(shape):
        args = [b[idx] for b in bs]
        r = _fold(name, args, dtype)
        out[idx] = bind_primitive(eqn, *args)[0] if r is None else r
    return [out]


def _reduce(eqn, ops):
    axes, o = tuple(eqn.params["axes"]), ops[0]
    op = REDUCTIONS[eqn.primitive.name]
    keep = [a for a in range(o.ndim) if a not in axes]
    t = np.transpose(o, keep + list(axes)).reshape(tuple(o.shape[a] for a in keep) + (-1,))
    r = np.empty(t.shape[:-1], object)
    for i in np.ndindex(r.shape):
        acc = t[i + (0,)]
        for j in range(1, t.shape[-1]):
            acc = op(acc, t[i + (j,)])
        r[i] = acc
    return [r]


def _arg_extremum(eqn, ops):
    """``argmax``/``argmin`` along one axis as a chain of compares and selects: the first index
    of the extremum, a NaN counting as the extremum (its first occurrence), as XLA's."""
    (axis,), o = eqn.params["axes"], ops[0]
    idx_dt = eqn.params["index_dtype"]
    better_than = jax.lax.gt if eqn.primitive.name == "argmax" else jax.lax.lt
    moved = np.moveaxis(o, axis, -1)
    out = np.empty(moved.shape[:-1], object)
    for pos in np.ndindex(out.shape):
        best, arg = moved[pos + (0,)], np.zeros((), idx_dt)[()]
        for j in range(1, moved.shape[-1]):
            x = moved[pos + (j,)]
            take = jax.lax.bitwise_or(better_than(x, best),
                                      jax.lax.bitwise_and(jax.lax.ne(x, x), jax.lax.eq(best, best)))
            best = jax.lax.select(take, x, best)
            arg = jax.lax.select(take, np.asarray(j, idx_dt)[()], arg)
        out[pos] = arg
    return [out]


def _fold_concrete(eqn, ops):
    with jax.ensure_compile_time_eval():
        vals = [concrete_array(o, v.aval.dtype) for o, v in zip(ops, eqn.invars, strict=True)]
        outs = bind_primitive(eqn, *vals)
    return [scalar_objects(np.asarray(o)) for o in outs]


def _linalg(eqn, rule, ops, loops=False):
    specs = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in eqn.invars]
    closed = jax.make_jaxpr(lambda *xs: rule.formula(eqn, *xs))(*specs)
    return evaluate_scalar(closed.jaxpr, closed.consts, *ops, loops=loops)


def _bind_materialised(eqn, ops):
    """Fallback: re-assemble the operands, bind the equation unchanged, split the results."""
    vals = [materialise(o, v.aval.dtype) for o, v in zip(ops, eqn.invars, strict=True)]
    return [scalar_objects(o) for o in bind_unchanged(eqn, vals)]


def _known(ops) -> bool:
    return all(is_concrete(e) for o in ops for e in o.reshape(-1))


def _evaluate_equation(eqn, ops: list[np.ndarray], loops: bool = False) -> list[np.ndarray]:
    name = eqn.primitive.name
    inner = inlined_jaxpr(eqn)
    if inner is not None:
        return evaluate_scalar(inner.jaxpr, inner.consts, *ops, loops=loops)
    if loops and name == "scan":
        return _scan(eqn, ops)
    if name == "cond":
        return _cond(eqn, ops, loops)
    if name in _STRUCTURAL:
        out = _STRUCTURAL[name](eqn, ops)
        return _bind_materialised(eqn, ops) if out is None else out
    if name in FOLDABLE and _known(ops):
        return _fold_concrete(eqn, ops)
    if name in ELEMENTWISE:
        return _elementwise(eqn, ops)
    if name in MOVEMENT and _known(ops[1:]):
        return select_elements(eqn, ops)
    if name in MULTI_MOVEMENT:
        return join_elements(eqn, ops)
    if name in UPDATES and _known([ops[i] for i in update_indices(eqn)]):
        return update_elements(eqn, ops)
    if loops and name == "dynamic_update_slice":
        return _dynamic_update(eqn, ops)
    if name in REDUCTIONS:
        return _reduce(eqn, ops)
    if name in ("argmax", "argmin") and len(eqn.params["axes"]) == 1:
        return _arg_extremum(eqn, ops)
    rule = linalg_rule(eqn)
    if rule is not None:
        return _linalg(eqn, rule, ops, loops)
    return _bind_materialised(eqn, ops)


def _literal(lit) -> np.ndarray:
    return scalar_objects(np.asarray(lit.val, dtype=lit.aval.dtype))


def evaluate_scalar(jaxpr, consts: Sequence, *args, loops: bool = False) -> list[np.ndarray]:
    """Evaluate ``jaxpr`` on object arrays of scalars (arrays are split with
    :func:`scalar_objects`); returns one object array per output.  ``loops``: a ``lax.scan``
    stays a loop over a scalarised body (:func:`_scan`; else it is bound on the re-assembled
    arrays) and a ``dynamic_update_slice`` at a traced start becomes selects."""
    return interpret(jaxpr, consts, args, functools.partial(_evaluate_equation, loops=loops),
                     convert=scalar_objects, literal=_literal)


def scalarize(fun: Callable, loops: bool = False) -> Callable:
    """``fun`` evaluated scalar by scalar (see the module docstring).

    Under ``jax.vmap`` each element is one vector over the draw axis, so the batched program has
    only elementwise operations on vectors of one shape (no slices, concatenations, transposes
    or small batched matrices), which XLA fuses into a few loops.  Non-array arguments are
    static; inputs and outputs are pytrees of arrays.  ``loops``: see :func:`evaluate_scalar`.
    """

    def wrapped(*args):
        closed, flat, out_shape = trace_flat(fun, args)
        out = evaluate_scalar(closed.jaxpr, closed.consts, *flat, loops=loops)
        out_flat, out_tree = jax.tree_util.tree_flatten(out_shape)
        res = [materialise(o, s.dtype) for o, s in zip(out, out_flat, strict=True)]
        return jax.tree_util.tree_unflatten(out_tree, res)

    return wrapped
