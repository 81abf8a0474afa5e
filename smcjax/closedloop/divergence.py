"""When a closed-loop run counts as *diverged*: one documented test, pure JAX, one draw at a time.

A run is diverged when any of these holds (checked in this order; the first one is its ``reason``):

1. ``solver``: the solver did not finish (diffrax status other than ``successful``, e.g.
   ``max_steps_reached``, ``nonfinite``, ``dt_min_reached``);
2. ``nonfinite``: a metric or the final closed-loop state is NaN or ±inf;
3. ``error_bound``: the tracking error e = q_c − q (Eq. (17)) left a physical bound at some
   accepted step,

       max_t |e_i(t)| > ERROR_BOUND_FACTOR · size,    ERROR_BOUND_FACTOR = 100,

   with ``size`` the characteristic size of the generalised coordinates
   (:attr:`smcjax.model.problem.TrackingProblem.characteristic_size`): the rod length L for the
   spherical pendulum's Cartesian coordinates (bound 300 m for L = 3 m), π for the triple
   pendulum's angles (bound 314 rad: an actual link 50 turns away from its nominal one).

Why this bound.  Measured with :func:`~smcjax.closedloop.simulate.simulate` at the paper's
set-ups (spherical: Dopri5, h = 1e-4; triple: rtol 1e-8, atol 1e-10), 10 s: with the paper's
controllers (spherical: PID, sign SMC, diagonal SMC; triple: PID, matrix SMC) max|e| ≤ 6e-3;
without control (u = 0) max|e| = 17.6 m = 5.9 L (spherical)
and 17.1 rad = 5.5 π (triple; links 2 and 3 wind, so angles are not bounded by π).  A numerically
diverging run grows geometrically, by |R(hλ)| per step (1.5e26 for the issue-12 example
``--t1 0.05 --dt 20 --force``, which ends at max|e| = 1728 m = 576 L after one step), so any
bound far above the physical errors and far below overflow catches it: 100 · size leaves a
factor ≥ 17 over the uncontrolled 10 s runs and flags the one-step example.  "Diverged" also
covers a *physical* runaway of the actual system from the nominal one: without control over
100 s the errors reach 457 m (spherical: the actual bob falls away, q_c,z = −241 m) and 1387 rad
at 434 rad/s (triple: the nominal Q^c pumps energy into the actual links); both are flagged,
with the reason ``error_bound``.

The state itself is not bounded (angles of a winding link grow without bound in physical motion);
the nominal state enters through the finiteness test and through e.

A diverged run whose solver succeeded gets the status :data:`DIVERGED_STATUS` (the name
``"diverged"``, appended to :data:`smcjax.closedloop.simulate.STATUS_NAMES` after diffrax's names,
so diffrax's indices do not move); a solver failure keeps diffrax's status.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

#: max|e_i| above this many system sizes counts as diverged (see the module docstring)
ERROR_BOUND_FACTOR: float = 100.0
#: the status name of a run that diverged while its solver reported success
DIVERGED: str = "diverged"
#: its index in :data:`smcjax.closedloop.simulate.STATUS_NAMES` (after diffrax's 14 names)
DIVERGED_STATUS: int = 14
#: ``Divergence.reason`` -> name (0: not diverged)
DIVERGENCE_REASONS: tuple[str, ...] = ("none", "solver", "nonfinite", "error_bound")
#: ``reason`` -> one line for people (``smcjax run`` prints it)
REASON_TEXT: dict[str, str] = {
    "none": "did not diverge",
    "solver": "the solver did not finish",
    "nonfinite": "a metric or the final state is not finite (NaN/inf)",
    "error_bound": "max|e_i| exceeded {factor:g} x the system size {size:g} (bound {bound:g})",
}


class Divergence(NamedTuple):
    """The verdict on one run (arrays; batched when computed under ``vmap``)."""

    diverged: Array  # bool
    status: Array  # int32 index into STATUS_NAMES: the solver's, or DIVERGED_STATUS
    reason: Array  # int32 index into DIVERGENCE_REASONS


def error_bound(problem) -> Array:
    """The bound on max_t |e_i(t)|: ``ERROR_BOUND_FACTOR · problem.characteristic_size``."""
    return ERROR_BOUND_FACTOR * jnp.asarray(problem.characteristic_size)


def _all_finite(tree) -> Array:
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    if not leaves:
        return jnp.asarray(True)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def check_divergence(problem, metrics, final_state, solver_status) -> Divergence:
    """Tests 1-3 of the module docstring for one run (pure JAX: use under ``jit``/``vmap``).

    ``metrics``: :class:`~smcjax.closedloop.metrics.Metrics` of the run; ``final_state``: its
    :class:`~smcjax.closedloop.signals.ClosedLoopState` at t₁ (or ``None``); ``solver_status``:
    the solver's index into ``STATUS_NAMES`` (0 = successful).  Batched kernels call it per draw,
    e.g. ``eqx.filter_vmap(check_divergence, in_axes=(axes, 0, 0, 0))(problems, metrics, final,
    status)``.
    """
    solver_status = jnp.asarray(solver_status, jnp.int32)
    failed = solver_status != 0
    finite = _all_finite((metrics, final_state))
    beyond = jnp.any(metrics.max_abs_error > error_bound(problem))  # NaN compares False: test 2
    reason = jnp.where(failed, 1, jnp.where(~finite, 2, jnp.where(beyond, 3, 0))).astype(jnp.int32)
    diverged = reason != 0
    status = jnp.where(~failed & diverged, jnp.int32(DIVERGED_STATUS), solver_status)
    return Divergence(diverged=diverged, status=status, reason=reason)


def describe_divergence(problem, metrics, reason, status_name: str) -> str:
    """One line saying why a (concrete, unbatched) run diverged, for people."""
    name = DIVERGENCE_REASONS[int(reason)]
    size = float(problem.characteristic_size)
    text = REASON_TEXT[name].format(factor=ERROR_BOUND_FACTOR, size=size, bound=ERROR_BOUND_FACTOR * size)
    if name == "error_bound":
        text += f": max|e| = {float(jnp.max(metrics.max_abs_error)):.4g}"
    elif name == "solver":
        text += f" (status {status_name})"
    return text


__all__ = ["DIVERGED", "DIVERGED_STATUS", "DIVERGENCE_REASONS", "ERROR_BOUND_FACTOR", "Divergence",
           "check_divergence", "describe_divergence", "error_bound"]
