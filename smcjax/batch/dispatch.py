"""Many closed-loop runs in one compiled computation.

``simulate_batch(build, params, controller)`` maps over the leading axis of every leaf of
``params`` (e.g. ``{"m": (N,), "g": (N,), "cd": (N,)}`` of uncertain draws), builds a
:class:`TrackingProblem` per draw with ``build(params_i)`` and simulates it with one controller
(or with a batch of controllers when ``batch_controller=True``).

The integration paths give the same :class:`~smcjax.closedloop.metrics.Metrics`:

* ``method="diffrax"``: ``jax.vmap`` of :func:`smcjax.simulate.simulate` (any diffrax solver,
  adaptive steps, saved trajectories, diffrax adjoints);
* ``method="fixed-step"``: the batched fixed-step explicit Runge–Kutta kernel of
  :mod:`smcjax.batch.fixed_step` (the sweep path: several times faster per draw);
* ``method="adaptive"``: the batched kernel with per-draw error-controlled steps of
  :mod:`smcjax.batch.adaptive` (explicit Dopri5/Tsit5 pairs or the stiff Rosenbrock methods
  Rodas5P/Rodas4/ROS3P, chosen by ``adaptive_method``; ``solver=Dopri5()``/``Tsit5()`` selects
  that pair; ``dt`` is the first step as in :func:`simulate`);
* ``method="auto"`` (default): the fixed-step kernel for a fixed-step explicit RK integration,
  the adaptive kernel for ``rtol``/``atol`` with an explicit pair (Dopri5, Tsit5 or no solver)
  and no diffrax-only option (``save_ts``, ``stepsize_controller``, ``adjoint``), else diffrax.
  The adaptive kernel's loop is differentiated in forward mode (``jax.jvp``); for ``jax.grad``
  pass ``gradients="reverse"`` (a checkpointed loop bounded by ``max_steps``) or use
  ``method="diffrax"``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx

from smcjax.batch.adaptive import ADAPTIVE_METHODS, EXPLICIT, simulate_adaptive_batch_from_params
from smcjax.batch.fixed_step import simulate_fixed_step_batch_from_params
from smcjax.closedloop.simulate import SimulationResult, simulate
from smcjax.closedloop.tableau import fixed_grid_steps, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

METHODS = ("auto", "diffrax", "fixed-step", "adaptive")

# simulate() keywords the fixed-step kernel understands; anything else sends "auto" to diffrax.
_FAST_KWARGS = frozenset(
    {"t1", "dt", "solver", "max_steps", "unroll", "chunk_size", "checkpoint_every", "lower_linalg"}
)
_KERNEL_ONLY = frozenset({"unroll", "chunk_size", "checkpoint_every", "lower_linalg"})
# simulate() keywords the adaptive kernel understands, and the options only it takes
_ADAPTIVE_KWARGS = frozenset({"t1", "dt", "solver", "rtol", "atol", "max_steps"})
_ADAPTIVE_ONLY = frozenset({"adaptive_method", "pcoeff", "icoeff", "linsolve", "extrema", "stage_loop",
                            "gradients"})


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


def _pair_name(solver) -> str | None:
    """The adaptive kernel's name for an explicit diffrax pair (``None``: not one it has)."""
    if solver is None:
        return "dopri5"
    for name, cls in EXPLICIT.items():
        if type(solver) is cls:
            return name
    return None


def adaptive_eligible(simulate_kwargs: dict) -> tuple[bool, str]:
    """Whether ``simulate_batch(..., **kwargs)`` can use the adaptive kernel, and why not."""
    extra = sorted(k for k, v in simulate_kwargs.items()
                   if k not in _ADAPTIVE_KWARGS | _ADAPTIVE_ONLY | {"lower_linalg"} and v is not None)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    if simulate_kwargs.get("rtol") is None or simulate_kwargs.get("atol") is None:
        return False, "the adaptive kernel needs rtol and atol"
    if simulate_kwargs.get("adaptive_method") is None and _pair_name(simulate_kwargs.get("solver")) is None:
        solver = simulate_kwargs.get("solver")
        return False, (f"{type(solver).__name__} is not one of the kernel's explicit pairs "
                       f"({', '.join(EXPLICIT)}); give adaptive_method (e.g. 'rodas5p') for a "
                       "stiff Rosenbrock method")
    return True, ""


def _adaptive(build, params, controller, batch_controller, simulate_kwargs):
    ok, why = adaptive_eligible(simulate_kwargs)
    if not ok:
        raise ConfigError(f"simulate_batch(method='adaptive'): {why}")
    kw = dict(simulate_kwargs)
    name = kw.pop("adaptive_method", None)
    solver = kw.pop("solver", None)
    name = _pair_name(solver) if name is None else str(name).lower()
    if name not in ADAPTIVE_METHODS:
        raise ConfigError(f"adaptive_method must be one of {', '.join(ADAPTIVE_METHODS)}, got {name!r}")
    kw["dt0"] = kw.pop("dt", 1e-4)  # simulate()'s dt is the first step of an adaptive run
    return simulate_adaptive_batch_from_params(build, params, controller,
                                               batch_controller=batch_controller, method=name, **kw)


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

    ``method``: ``"auto"`` (default), ``"diffrax"``, ``"fixed-step"`` or ``"adaptive"`` (see
    the module docstring).  The fixed-step kernel also accepts ``unroll`` (steps per loop
    iteration), ``chunk_size`` (draws per compiled call) and ``checkpoint_every`` (steps per
    gradient checkpoint); see :func:`smcjax.batch.fixed_step.simulate_fixed_step_batch`.  The
    adaptive kernel also accepts ``adaptive_method`` (``"dopri5"``, ``"tsit5"``, ``"rodas5p"``,
    ``"rodas4"``, ``"ros3p"``, ``"auto"``), ``pcoeff``/``icoeff``, ``linsolve`` and ``extrema``;
    see :func:`smcjax.batch.adaptive.simulate_adaptive_batch`.

    A draw that diverges is flagged in ``result.diverged[i]`` and does not affect the others
    (each draw is an independent lane).
    """
    if method not in METHODS:
        raise ConfigError(
            f"simulate_batch: method must be one of {', '.join(METHODS)}, got {method!r}"
        )
    if method == "auto":
        if fixed_step_eligible(simulate_kwargs)[0]:
            method = "fixed-step"
        elif adaptive_eligible(simulate_kwargs)[0]:
            method = "adaptive"
        else:
            method = "diffrax"
    if method == "adaptive":
        return _adaptive(build, params, controller, batch_controller, simulate_kwargs)
    bad = sorted(_ADAPTIVE_ONLY & {k for k, v in simulate_kwargs.items() if v is not None})
    if bad:
        raise ConfigError(f"simulate_batch(method={method!r}): {', '.join(bad)} only apply to 'adaptive'")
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


__all__ = ["METHODS", "adaptive_eligible", "example_builder", "fixed_step_eligible", "simulate_batch"]
