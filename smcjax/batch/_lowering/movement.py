"""Data movement on object arrays of scalars, resolved at trace time.

A slice, reshape, transpose, gather with known indices, concatenation, ... only picks elements:
binding the primitive on an array of element *numbers* (concretely, at trace time) tells which
input scalar lands in each output position, so the scalarised program holds no data movement.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch._lowering.trace import bind_primitive

#: data movement: the output elements are a fixed selection of the first operand's elements
#: (the other operands, e.g. gather indices or dynamic_slice starts, must be known at trace time)
MOVEMENT = frozenset({
    "slice", "squeeze", "reshape", "broadcast_in_dim", "transpose", "rev", "expand_dims",
    "gather", "dynamic_slice", "split",
})
#: data movement over several operands (all of them selected from)
MULTI_MOVEMENT = frozenset({"concatenate", "stack"})
#: writes into an array at known positions: the operand's position of each index operand
#: (``x.at[k].set(v)``: a scatter; ``lax.dynamic_update_slice``)
UPDATES = {"scatter": (1,), "dynamic_update_slice": None}


def concrete_array(o: np.ndarray, dtype) -> jax.Array:
    """The jax array of an object array of concrete scalars."""
    return jnp.asarray(np.asarray(o.tolist(), dtype=dtype).reshape(o.shape))


def _pick(src: np.ndarray, numbers, fill=None) -> np.ndarray:
    """``src.reshape(-1)[numbers]`` as an object array; number −1 takes ``fill``'s element."""
    numbers = np.asarray(numbers)
    out = np.empty(numbers.shape, object)
    for i in np.ndindex(numbers.shape):
        k = int(numbers[i])
        out[i] = fill[i] if k < 0 else src[k]
    return out


def _is_fill_gather(eqn) -> bool:
    return (eqn.primitive.name == "gather"
            and eqn.params.get("mode") == jax.lax.GatherScatterMode.FILL_OR_DROP)


def select_elements(eqn, ops: list[np.ndarray]) -> list[np.ndarray]:
    """A :data:`MOVEMENT` equation on object arrays: the selected scalars of ``ops[0]``."""
    avals = [v.aval for v in eqn.invars]
    src = ops[0].reshape(-1)
    with jax.ensure_compile_time_eval():
        rest = [concrete_array(o, a.dtype) for o, a in zip(ops[1:], avals[1:], strict=True)]
        numbers = jnp.arange(src.size, dtype=jnp.int32).reshape(ops[0].shape)
        if not _is_fill_gather(eqn):
            return [_pick(src, o) for o in bind_primitive(eqn, numbers, *rest)]
        # out-of-bounds indices give the fill value: number them −1 and take the fill value from
        # the same gather of a zero operand (JAX's default fill depends on the dtype)
        (shifted,) = bind_primitive(eqn, numbers + 1, *rest, fill_value=0)
        (filled,) = bind_primitive(eqn, jnp.zeros(avals[0].shape, avals[0].dtype), *rest)
    return [_pick(src, np.asarray(shifted) - 1, fill=np.asarray(filled))]


def join_elements(eqn, ops: list[np.ndarray]) -> list[np.ndarray]:
    """A :data:`MULTI_MOVEMENT` equation on object arrays: the scalars of all operands, joined."""
    offsets = np.cumsum([0] + [o.size for o in ops])
    with jax.ensure_compile_time_eval():
        numbers = [jnp.arange(offsets[i], offsets[i + 1], dtype=jnp.int32).reshape(o.shape)
                   for i, o in enumerate(ops)]
        outs = bind_primitive(eqn, *numbers)
    src = np.concatenate([o.reshape(-1) for o in ops])
    return [_pick(src, o) for o in outs]


def update_indices(eqn) -> list[int]:
    """The operand positions of an :data:`UPDATES` equation's indices."""
    if eqn.primitive.name == "scatter":
        return [1]
    return list(range(2, len(eqn.invars)))  # dynamic_update_slice(operand, update, *starts)


def update_elements(eqn, ops: list[np.ndarray]) -> list[np.ndarray]:
    """An :data:`UPDATES` equation whose indices are known, on object arrays: each output scalar
    is the operand's or the update's (a replacing scatter's duplicate indices: the one XLA
    picks for the numbered operands, as for any value)."""
    name, at = eqn.primitive.name, update_indices(eqn)
    data = [i for i in range(len(ops)) if i not in at]  # operand, updates
    offsets = np.cumsum([0] + [ops[i].size for i in data])
    with jax.ensure_compile_time_eval():
        args = list(ops)
        for j, i in enumerate(data):
            args[i] = jnp.arange(offsets[j], offsets[j + 1], dtype=jnp.int32).reshape(ops[i].shape)
        for i in at:
            args[i] = concrete_array(ops[i], eqn.invars[i].aval.dtype)
        if name == "scatter":
            outs = bind_primitive(eqn, *args)
        else:
            outs = [jax.lax.dynamic_update_slice(args[0], args[1], args[2:])]
    src = np.concatenate([ops[i].reshape(-1) for i in data])
    return [_pick(src, o) for o in outs]
