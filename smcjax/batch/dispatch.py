"""Many closed-loop runs in one compiled computation.

``simulate_batch(build, params, controller)`` maps over the leading axis of every leaf of
``params`` (e.g. ``{"m": (N,), "g": (N,), "cd": (N,)}`` of uncertain draws), builds a
:class:`TrackingProblem` per draw with ``build(params_i)`` and simulates it with one controller
(or with a batch of controllers when ``batch_controller=True``).

Two integration paths give the same :class:`~smcjax.closedloop.metrics.Metrics`:

* ``method="diffrax"``: ``jax.vmap`` of :func:`smcjax.simulate.simulate` (any diffrax solver,
  adaptive steps, saved trajectories, diffrax adjoints);
* ``method="fixed-step"``: the batched fixed-step explicit Runge–Kutta kernel of
  :mod:`smcjax.batch.fixed_step` (the sweep path: several times faster per draw);
* ``method="auto"`` (default): the kernel whenever the request is a fixed-step explicit RK
  integration without ``save_ts``/``stepsize_controller``/``rtol``/``adjoint``, else diffrax.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx

from smcjax.batch.fixed_step import simulate_fixed_step_batch_from_params
from smcjax.closedloop.simulate import SimulationResult, simulate
from smcjax.closedloop.tableau import fixed_grid_steps, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

METHODS = ("auto", "diffrax", "fixed-step")

# simulate() keywords the fixed-step kernel understands; anything else sends "auto" to diffrax.
_FAST_KWARGS = frozenset(
    {"t1", "dt", "solver", "max_steps", "unroll", "chunk_size", "checkpoint_every", "lower_linalg"}
)
_KERNEL_ONLY = frozenset({"unroll", "chunk_size", "checkpoint_every", "lower_linalg"})


def fixed_step_eligible(simulate_kwargs: dict) -> tuple[bool, str]:
    """Whether ``simulate_batch(..., **kwargs)`` can use the fixed-step kernel, and why not."""
    extra = sorted(k for k, v in simulate_kwargs.items() if k not in _FAST_KWARGS and v is not None)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    dt = simulate_kwargs.get("dt", 1e-4)
    if dt is None:
        return False, "dt=None (adaptive step) needs diffrax"
    solver = simulate_kwargs.get("solver")
    if tableau_of(solver) is None:
        return False, f"{type(solver).__name__} is not an explicit Runge-Kutta method"
    max_steps = simulate_kwargs.get("max_steps")
    if max_steps is not None:
        try:
            n = fixed_grid_steps(0.0, float(simulate_kwargs.get("t1", 10.0)), float(dt))
        except ValueError:
            return True, ""  # let the kernel raise the clear error
        if max_steps < n:
            return False, f"max_steps={max_steps} < {n} steps (diffrax reports max_steps_reached)"
    return True, ""


def simulate_batch(
    build: Callable[[Any], TrackingProblem],
    params: Any,
    controller: Controller,
    *,
    batch_controller: bool = False,
    method: str = "auto",
    **simulate_kwargs,
) -> SimulationResult:
    """Vectorised :func:`simulate` over the leading axis of ``params``; results are batched.

    ``method``: ``"auto"`` (default), ``"diffrax"`` or ``"fixed-step"`` (see the module
    docstring).  The fixed-step kernel also accepts ``unroll`` (steps per loop iteration),
    ``chunk_size`` (draws per compiled call) and ``checkpoint_every`` (steps per gradient
    checkpoint); see :func:`smcjax.batch.fixed_step.simulate_fixed_step_batch`.

    A draw that diverges is flagged in ``result.diverged[i]`` and does not affect the others
    (each draw is an independent lane).
    """
    if method not in METHODS:
        raise ConfigError(
            f"simulate_batch: method must be one of {', '.join(METHODS)}, got {method!r}"
        )
    if method == "auto":
        ok, _ = fixed_step_eligible(simulate_kwargs)
        method = "fixed-step" if ok else "diffrax"
    if method == "fixed-step":
        kw = dict(simulate_kwargs)
        kw.pop("max_steps", None)
        ok, why = fixed_step_eligible(simulate_kwargs)
        if not ok:
            raise ConfigError(f"simulate_batch(method='fixed-step'): {why}")
        return simulate_fixed_step_batch_from_params(
            build, params, controller, batch_controller=batch_controller, **kw
        )
    bad = sorted(_KERNEL_ONLY & set(simulate_kwargs))
    if bad:
        raise ConfigError(
            f"simulate_batch(method='diffrax'): {', '.join(bad)} only apply to 'fixed-step'"
        )
    ctrl_axis = 0 if batch_controller else None

    def one(p, c):
        return simulate(build(p), c, **simulate_kwargs)

    return eqx.filter_vmap(one, in_axes=(0, ctrl_axis))(params, controller)


def example_builder(example, nominal: dict | None = None) -> Callable[[dict], TrackingProblem]:
    """``build(params)`` for a paper example: ``params`` holds (batched) actual parameters."""

    def build(params):
        return example.problem(actual=params, nominal=nominal)

    return build


__all__ = ["METHODS", "example_builder", "fixed_step_eligible", "simulate_batch"]
