"""Many closed-loop runs in one compiled computation: ``jax.vmap`` of :func:`simulate`.

``simulate_batch(build, params, controller)`` maps over the leading axis of every leaf of
``params`` (e.g. ``{"m": (N,), "g": (N,), "cd": (N,)}`` of uncertain draws), builds a
:class:`TrackingProblem` per draw with ``build(params_i)`` and simulates it with one controller
(or with a batch of controllers when ``batch_controller=True``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx

from smcjax.controllers import Controller
from smcjax.simulate import SimulationResult, TrackingProblem, simulate


def simulate_batch(
    build: Callable[[Any], TrackingProblem],
    params: Any,
    controller: Controller,
    *,
    batch_controller: bool = False,
    **simulate_kwargs,
) -> SimulationResult:
    """Vectorised :func:`simulate` over the leading axis of ``params``; results are batched.

    A draw that diverges is flagged in ``result.diverged[i]`` and does not affect the others
    (each draw is an independent lane of the vmap).
    """
    ctrl_axis = 0 if batch_controller else None

    def one(p, c):
        return simulate(build(p), c, **simulate_kwargs)

    return eqx.filter_vmap(one, in_axes=(0, ctrl_axis))(params, controller)


def example_builder(example, nominal: dict | None = None) -> Callable[[dict], TrackingProblem]:
    """``build(params)`` for a paper example: ``params`` holds (batched) actual parameters."""

    def build(params):
        return example.problem(actual=params, nominal=nominal)

    return build


__all__ = ["example_builder", "simulate_batch"]
