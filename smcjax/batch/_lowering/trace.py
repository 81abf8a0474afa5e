"""Tracing a function to a jaxpr and walking it: the one module that reads jaxpr structure.

Everything here is public JAX: :func:`jax.make_jaxpr`, :mod:`jax.extend.core` (``Jaxpr``,
``JaxprEqn``, ``Literal``, ``DebugInfo``), :class:`jax.core.Tracer` and :func:`jax.core.eval_jaxpr`.
What is *not* a documented API is the parameter layout of the primitives looked into: the name of
the inlined body of ``jit``/``closed_call``/``custom_jvp_call``/``custom_vjp_call``, ``cond``'s
``branches``, ``platform_index``'s ``platforms`` (read here: :func:`inlined_jaxpr`,
:func:`cond_branches`, :func:`platform_branch`) and the parameters of the linear-algebra rules
(declared in :data:`smcjax.batch._lowering.linalg.RULES`).
``tests/test_simd.py::test_jax_jaxpr_layout_is_the_one_the_lowering_reads`` fails when a JAX
upgrade changes them (see README.md beside this file).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.core
import jax.extend.core as jex

#: call-like primitives whose body is inlined, and the parameter holding it (a ClosedJaxpr).
#: ``pjit`` is the name older JAX versions give ``jit``.
INLINED_CALLS = {
    "jit": "jaxpr",
    "pjit": "jaxpr",
    "closed_call": "call_jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
}
#: :func:`jax.default_backend` -> the lowering-platform names ``platform_index`` lists
_BACKEND_PLATFORMS = {"cpu": ("cpu",), "tpu": ("tpu",), "gpu": ("cuda", "rocm")}


def trace_flat(fun: Callable, args: tuple) -> tuple[jex.ClosedJaxpr, list, Any]:
    """Trace ``fun(*args)`` (non-array leaves static) to a closed jaxpr over the flat array
    leaves: ``(closed_jaxpr, flat_leaves, out_shape)``."""
    arrays, static = eqx.partition(args, eqx.is_array)
    flat, treedef = jax.tree_util.tree_flatten(arrays)

    def flat_fun(*leaves):
        return fun(*eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static))

    closed, out_shape = jax.make_jaxpr(flat_fun, return_shape=True)(*flat)
    return closed, flat, out_shape


def is_concrete(x) -> bool:
    """Whether ``x`` is a value known at trace time (not a :class:`jax.core.Tracer`)."""
    return not isinstance(x, jax.core.Tracer)


def interpret(jaxpr: jex.Jaxpr, consts: Sequence, args: Sequence,
              evaluate_equation: Callable[[jex.JaxprEqn, list], list],
              convert: Callable = lambda x: x,
              literal: Callable[[jex.Literal], Any] = lambda lit: lit.val) -> list:
    """Evaluate ``jaxpr`` equation by equation with ``evaluate_equation(eqn, invals) -> outvals``.

    ``convert`` maps the constants and arguments into the interpreter's value type, ``literal``
    a :class:`jax.extend.core.Literal` operand.  (The loop of :func:`jax.core.eval_jaxpr`, with
    the equation's evaluation left to the caller.)
    """
    env = {}

    def read(v):
        return literal(v) if isinstance(v, jex.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = convert(c)
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = convert(a)
    for eqn in jaxpr.eqns:
        outs = evaluate_equation(eqn, [read(v) for v in eqn.invars])
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = o  # a DropVar is written and never read
    return [read(v) for v in jaxpr.outvars]


def bind_unchanged(eqn: jex.JaxprEqn, invals: Sequence) -> list:
    """The equation's primitive applied to ``invals`` exactly as JAX would (its bind parameters,
    context and source info): :func:`jax.core.eval_jaxpr` of a one-equation jaxpr."""
    invars, values = [], []
    for v, x in zip(eqn.invars, invals, strict=True):
        if not isinstance(v, jex.Literal) and all(v is not w for w in invars):
            invars.append(v)
            values.append(x)
    info = jex.DebugInfo("smcjax.batch._lowering", eqn.primitive.name,
                         tuple(f"x{i}" for i in range(len(invars))),
                         tuple(f"y{i}" for i in range(len(eqn.outvars))))
    one = jex.Jaxpr((), invars, eqn.outvars, [eqn], eqn.effects, info)
    return jax.core.eval_jaxpr(one, (), *values)


def inlined_jaxpr(eqn: jex.JaxprEqn) -> jex.ClosedJaxpr | None:
    """The body of a call-like equation (:data:`INLINED_CALLS`), or ``None``."""
    key = INLINED_CALLS.get(eqn.primitive.name)
    return None if key is None else eqn.params[key]


def cond_branches(eqn: jex.JaxprEqn) -> Sequence[jex.ClosedJaxpr]:
    """The branches of a ``cond`` equation (operands: the branch index, then the branches' inputs)."""
    return eqn.params["branches"]


def platform_branch(eqn: jex.JaxprEqn) -> int | None:
    """The value of a ``platform_index`` equation (from :func:`jax.lax.platform_dependent`) on
    the default backend, or ``None`` where that is not known at trace time.

    ``platforms`` lists, per branch, a tuple of lowering platforms or ``None`` (the default
    branch).  On a GPU backend a branch naming ``cuda`` or ``rocm`` cannot be told apart here:
    ``None``, and the equation is bound unchanged (XLA resolves it).
    """
    names = _BACKEND_PLATFORMS.get(jax.default_backend(), (jax.default_backend(),))
    platforms = eqn.params["platforms"]
    named = [i for i, ps in enumerate(platforms) if ps is not None and set(ps) & set(names)]
    if len(names) > 1 and named:
        return None
    if named:
        return named[0]
    return next((i for i, ps in enumerate(platforms) if ps is None), None)


def bind_primitive(eqn: jex.JaxprEqn, *vals, **overrides) -> list:
    """``eqn``'s primitive bound on ``vals`` (any dtypes) with its parameters, some overridden:
    a list of outputs.

    Only for the plain ``jax.lax`` primitives the scalar evaluator lists (elementwise, data
    movement, reductions), whose equation parameters are their bind parameters; anything else
    goes through :func:`bind_unchanged`.
    """
    out = eqn.primitive.bind(*vals, **{**eqn.params, **overrides})
    return list(out) if eqn.primitive.multiple_results else [out]
