"""Many closed-loop runs in one compiled computation: :func:`simulate_batch`.

``simulate_batch(build, params, controller, engine)`` maps over the leading axis of every leaf
of ``params`` (e.g. ``{"m": (N,), "g": (N,), "cd": (N,)}`` of uncertain draws), builds a
:class:`TrackingProblem` per draw with ``build(params_i)`` and integrates it with one controller
(or a batch of controllers, ``batch_controller=True``) on ``engine``, a value of
:mod:`smcjax.batch.engine` (:class:`~smcjax.batch.engine.FixedStep`,
:class:`~smcjax.batch.engine.Adaptive`, :class:`~smcjax.batch.engine.Diffrax`) as
:func:`~smcjax.batch.engine.select_engine` chooses it.  The keyword form
``simulate_batch(build, params, controller, t1=..., dt=..., method="auto", ...)`` is kept: it
asks ``select_engine`` with those keywords (``method="auto"``: fixed step → the fixed-step
kernel; ``rtol``/``atol`` with an explicit pair → the adaptive kernel; else diffrax).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax

from smcjax._validation import is_concrete
from smcjax.batch.engine import ENGINE_METHODS as ENGINE_METHODS
from smcjax.batch.engine import FORWARD_MODE_MAX_INPUTS as FORWARD_MODE_MAX_INPUTS
from smcjax.batch.engine import METHODS as METHODS
from smcjax.batch.engine import Engine, differentiated, select_engine
from smcjax.batch.engine import adaptive_eligible as adaptive_eligible
from smcjax.batch.engine import fixed_step_eligible as fixed_step_eligible
from smcjax.closedloop.simulate import SimulationResult
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem


def simulate_batch(
    build: Callable[[Any], TrackingProblem],
    params: Any,
    controller: Controller,
    engine: Engine | None = None,
    *,
    batch_controller: bool = False,
    method: str = "auto",
    draw_index=None,
    **simulate_kwargs,
) -> SimulationResult:
    """Vectorised :func:`simulate` over the leading axis of ``params`` on ``engine``; results are batched.

    ``engine``: an :class:`~smcjax.batch.engine.Engine` value; without one, ``method`` and the
    ``simulate`` keywords go to :func:`~smcjax.batch.engine.select_engine`.  An adaptive request
    takes the explicit pair of ``solver`` (Dormand–Prince 5 by default) unless it names
    ``adaptive_method="auto"``: then :func:`~smcjax.batch.adaptive.choose_method` picks the pair
    or Rodas5P on the first draw's closed loop (concrete inputs only: it runs on the host).
    A draw that diverges is flagged in ``result.diverged[i]`` and does not affect the others
    (each draw is an independent lane).  ``draw_index``: the draws' global indices (the sampled
    loop keys its measurement noise by them; default 0, 1, ...).
    """
    if engine is None:
        problem, ctrl0 = (_first_draw(build, params, controller, batch_controller)
                          if str(simulate_kwargs.get("adaptive_method")).lower() == "auto" else (None, None))
        engine, _ = select_engine(simulate_kwargs, problem, ctrl0, method=method)
    elif not isinstance(engine, Engine):
        raise ConfigError(f"simulate_batch: engine must be an Engine (FixedStep, Adaptive, Diffrax), "
                          f"got {type(engine).__name__}")
    elif simulate_kwargs or method != "auto":
        raise ConfigError("simulate_batch: give an engine or method/simulate keywords, not both "
                          f"(got {', '.join(sorted(simulate_kwargs)) or 'method'} with the engine)")
    return engine.run(build, params, controller, batch_controller=batch_controller, draw_index=draw_index)


def _first_draw(build, params, controller: Controller, batch_controller: bool) -> tuple[TrackingProblem, Controller]:
    """The closed loop of draw 0 (``adaptive_method="auto"``: :func:`choose_method` needs it, on the host)."""
    if not all(is_concrete(x) for x in jax.tree_util.tree_leaves((params, controller))):
        raise ConfigError("adaptive_method='auto' needs concrete inputs (the step-stability guard runs on the "
                          "host): call smcjax.batch.adaptive.choose_method() outside jit and pass its choice "
                          "as adaptive_method")
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
    return build(first(params)), first(controller) if batch_controller else controller


def example_builder(example, nominal: dict | None = None) -> Callable[[dict], TrackingProblem]:
    """``build(params)`` for a paper example: ``params`` holds (batched) actual parameters."""

    def build(params):
        return example.problem(actual=params, nominal=nominal)

    return build


#: engines of :func:`plan_gradients`: a ``simulate_batch`` method or an adaptive-kernel method name
GRADIENT_ENGINES = ENGINE_METHODS


@dataclasses.dataclass(frozen=True)
class GradientPlan:
    """How a batch of closed loops is simulated and differentiated (:func:`plan_gradients`).

    ``forward``: the engine of a plain run; ``gradient``: the engine inside the differentiated
    function (same numbers); ``reason``: why (from :func:`~smcjax.batch.engine.select_engine`).
    """

    forward: Engine
    gradient: Engine
    reason: str

    @property
    def engine(self) -> str:
        return self.gradient.kind

    @property
    def method(self) -> str:
        return self.gradient.to_dict()["method"]

    @property
    def gradients(self) -> str:
        return self.gradient.gradients

    def value_and_grad(self, fun: Callable, has_aux: bool = False) -> Callable:
        """:meth:`Engine.value_and_grad` of the gradient engine (reverse or forward mode)."""
        return self.gradient.value_and_grad(fun, has_aux=has_aux)

    def to_dict(self) -> dict:
        """The record for result metadata (``tuning.json``): engine, method, mode, reason, the engine."""
        return {"engine": self.engine, "method": self.method, "gradients": self.gradients,
                "reason": self.reason, "options": self.gradient.to_dict()}


def plan_gradients(
    simulate_kwargs: Mapping,
    problem: TrackingProblem | None = None,
    controller: Controller | None = None,
    *,
    engine: str = "auto",
    inputs: int | None = None,
    gradients: str = "auto",
    checkpoints: int | None = None,
    implementation=None,
    fixed_nominal: bool = False,
) -> GradientPlan:
    """The forward and the differentiated engine of ``simulate_batch(..., **simulate_kwargs)``:
    :func:`~smcjax.batch.engine.select_engine` with ``purpose="gradient"`` (the one rule; see it),
    and the same engine for a plain run (for the adaptive kernel: its forward-mode loop).
    ``fixed_nominal``: only inputs outside the nominal system of Eq. (13) are differentiated
    (:func:`~smcjax.batch.engine.differentiated`)."""
    fwd, why = select_engine({k: v for k, v in simulate_kwargs.items() if k != "gradients"}, problem, controller,
                             method=engine, implementation=implementation)
    if gradients == "auto" and simulate_kwargs.get("gradients") is not None:
        gradients = simulate_kwargs["gradients"]
    grad, mode = differentiated(fwd, inputs=inputs, gradients=gradients, checkpoints=checkpoints,
                                fixed_nominal=fixed_nominal)
    return GradientPlan(fwd, grad, f"{why}; {mode}")


__all__ = ["FORWARD_MODE_MAX_INPUTS", "GRADIENT_ENGINES", "METHODS", "GradientPlan", "adaptive_eligible",
           "example_builder", "fixed_step_eligible", "plan_gradients", "simulate_batch"]
