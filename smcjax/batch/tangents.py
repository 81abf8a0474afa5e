"""Loop carries that enter JAX's forward-mode and batching rules already "live": a trace-time saving.

``jax.jvp`` of a ``lax.while_loop`` (or ``scan``) finds which carries have a nonzero tangent by a
fixpoint: it differentiates the loop body with the carries whose *initial* value has a tangent,
sees which body outputs got one, and repeats until nothing changes; ``jax.vmap`` of the
differentiated loop (``jax.jacfwd``: one tangent per tuned parameter) runs the same fixpoint for
the batched carries.  Each pass re-transforms the whole body.  A closed loop's start (x₀ = the
initial condition, zero monitors) does not depend on the gains, so the first pass sees almost no
tangents and the fixpoint takes several passes over a body of ~10⁴ equations (measured on the
4-joint arm's training step: 37.5 s of trace and lowering).

:func:`seeded` gives the carries that the fixpoint reaches anyway a tangent from the start,
exactly: ``where(False, anchor, leaf)`` selects ``leaf`` (bit for bit, −0.0 and NaN included) and
its tangent is ``select(False, d anchor, d leaf)`` = d leaf, a real zero instead of a symbolic one
where d leaf was symbolic, batched wherever ``anchor`` is.  Both fixpoints then close in one pass.
:func:`anchor` is the zero scalar that depends on every inexact leaf of the loop's inputs (the
problem's parameters, the controller's gains): whatever is differentiated, the seeded carries get
its tangent.  The values, and the compiled program's arithmetic, are unchanged (the selects on a
constant predicate fold away); only carries that would stay tangent-free are worth leaving out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_NEVER = False  # the select predicate: the first branch (the anchor) is never taken


def anchor(*trees) -> jax.Array:
    """0.0, depending (through a never-taken select) on every inexact array leaf of ``trees``."""
    leaves = [x for x in jax.tree_util.tree_leaves(trees)
              if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.inexact)]
    dtype = jnp.result_type(float)
    if not leaves:
        return jnp.zeros((), dtype)
    total = jnp.sum(jnp.concatenate([jnp.ravel(jnp.real(x)).astype(dtype) for x in leaves]))  # one sum
    return jnp.where(_NEVER, total, jnp.zeros((), dtype))


def seeded(tree, anchor_value: jax.Array):
    """``tree``, each inexact leaf passed through ``where(False, anchor, leaf)`` (module docstring).

    ``anchor_value``: a scalar, or one per entry of the leaves' leading axis (per draw)."""
    a = jnp.asarray(anchor_value)

    def one(leaf):
        if not (isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jnp.inexact)):
            return leaf
        shaped = jnp.broadcast_to(a.reshape(a.shape + (1,) * (leaf.ndim - a.ndim)), leaf.shape)
        return jnp.where(_NEVER, shaped.astype(leaf.dtype), leaf)

    return jax.tree_util.tree_map(one, tree)


__all__ = ["anchor", "seeded"]
