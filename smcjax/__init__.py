"""smcjax: differentiable FECM reference control + continuous sliding-mode compensators in JAX.

Implements Cho, Wanichanon & Udwadia (2018), *Continuous sliding mode controllers for
multi-input multi-output systems*, Nonlinear Dynamics.  Importing smcjax changes no global JAX
configuration; enable float64 yourself with ``jax.config.update("jax_enable_x64", True)``.

The names below are re-exported explicitly (the ``TYPE_CHECKING`` block, for type checkers and
readers) and loaded on first access (module ``__getattr__``, PEP 562): ``import smcjax`` itself
loads no JAX, so that the ``smcjax`` command parses its options (and answers ``--help``) at once;
``smcjax.simulate`` then costs what JAX, diffrax and the core modules cost.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from smcjax._version import __version__ as __version__
from smcjax.errors import ConfigError as ConfigError
from smcjax.errors import SmcjaxError as SmcjaxError

if TYPE_CHECKING:  # the explicit re-exports; at run time they load on first access (__getattr__ below)
    from smcjax.batch import example_builder as example_builder
    from smcjax.batch import simulate_batch as simulate_batch
    from smcjax.closedloop.implementation import Implementation as Implementation
    from smcjax.closedloop.metrics import METRIC_INFO as METRIC_INFO
    from smcjax.closedloop.metrics import Metrics as Metrics
    from smcjax.closedloop.sampled import SampledSimulationResult as SampledSimulationResult
    from smcjax.closedloop.sampled import simulate_sampled as simulate_sampled
    from smcjax.closedloop.signals import ClosedLoopState as ClosedLoopState
    from smcjax.closedloop.signals import closed_loop_signals as closed_loop_signals
    from smcjax.closedloop.simulate import STATUS_NAMES as STATUS_NAMES
    from smcjax.closedloop.simulate import SimulationResult as SimulationResult
    from smcjax.closedloop.simulate import Trajectory as Trajectory
    from smcjax.closedloop.simulate import simulate as simulate
    from smcjax.control.controllers import CONTROLLERS as CONTROLLERS
    from smcjax.control.controllers import PID as PID
    from smcjax.control.controllers import AdaptiveDiagonalSMC as AdaptiveDiagonalSMC
    from smcjax.control.controllers import AdaptiveMatrixSMC as AdaptiveMatrixSMC
    from smcjax.control.controllers import BoundaryLayerSMC as BoundaryLayerSMC
    from smcjax.control.controllers import Controller as Controller
    from smcjax.control.controllers import CubicSwitching as CubicSwitching
    from smcjax.control.controllers import DiagonalSMC as DiagonalSMC
    from smcjax.control.controllers import LinearSwitching as LinearSwitching
    from smcjax.control.controllers import MatrixSMC as MatrixSMC
    from smcjax.control.controllers import NoControl as NoControl
    from smcjax.control.controllers import SignSMC as SignSMC
    from smcjax.control.controllers import SuperTwistingSMC as SuperTwistingSMC
    from smcjax.control.controllers import TanhSwitching as TanhSwitching
    from smcjax.control.controllers import make_controller as make_controller
    from smcjax.control.controllers import sliding_surface as sliding_surface
    from smcjax.control.controllers import switching_gain as switching_gain
    from smcjax.model.constraints import Constraint as Constraint
    from smcjax.model.constraints import ConstraintSet as ConstraintSet
    from smcjax.model.constraints import HolonomicConstraint as HolonomicConstraint
    from smcjax.model.constraints import NonholonomicConstraint as NonholonomicConstraint
    from smcjax.model.fecm import constrained_acceleration as constrained_acceleration
    from smcjax.model.fecm import constraint_force as constraint_force
    from smcjax.model.fecm import reference_control_force as reference_control_force
    from smcjax.model.mechanics import LagrangianSystem as LagrangianSystem
    from smcjax.model.mechanics import MechanicalSystem as MechanicalSystem
    from smcjax.model.problem import TrackingProblem as TrackingProblem
    from smcjax.systems import PAPER_EXAMPLES as PAPER_EXAMPLES
    from smcjax.systems import PaperExample as PaperExample
    from smcjax.systems import SphericalPendulum as SphericalPendulum
    from smcjax.systems import TriplePendulum as TriplePendulum
    from smcjax.systems import get_example as get_example

#: public name -> the module it is re-exported from
_LAZY: dict[str, str] = {
    "example_builder": "smcjax.batch",
    "simulate_batch": "smcjax.batch",
    "Implementation": "smcjax.closedloop.implementation",
    "SampledSimulationResult": "smcjax.closedloop.sampled",
    "simulate_sampled": "smcjax.closedloop.sampled",
    "METRIC_INFO": "smcjax.closedloop.metrics",
    "Metrics": "smcjax.closedloop.metrics",
    "ClosedLoopState": "smcjax.closedloop.signals",
    "closed_loop_signals": "smcjax.closedloop.signals",
    "STATUS_NAMES": "smcjax.closedloop.simulate",
    "SimulationResult": "smcjax.closedloop.simulate",
    "Trajectory": "smcjax.closedloop.simulate",
    "simulate": "smcjax.closedloop.simulate",
    "CONTROLLERS": "smcjax.control.controllers",
    "PID": "smcjax.control.controllers",
    "BoundaryLayerSMC": "smcjax.control.controllers",
    "Controller": "smcjax.control.controllers",
    "AdaptiveDiagonalSMC": "smcjax.control.controllers",
    "AdaptiveMatrixSMC": "smcjax.control.controllers",
    "CubicSwitching": "smcjax.control.controllers",
    "DiagonalSMC": "smcjax.control.controllers",
    "LinearSwitching": "smcjax.control.controllers",
    "MatrixSMC": "smcjax.control.controllers",
    "NoControl": "smcjax.control.controllers",
    "SignSMC": "smcjax.control.controllers",
    "SuperTwistingSMC": "smcjax.control.controllers",
    "TanhSwitching": "smcjax.control.controllers",
    "make_controller": "smcjax.control.controllers",
    "sliding_surface": "smcjax.control.controllers",
    "switching_gain": "smcjax.control.controllers",
    "Constraint": "smcjax.model.constraints",
    "ConstraintSet": "smcjax.model.constraints",
    "HolonomicConstraint": "smcjax.model.constraints",
    "NonholonomicConstraint": "smcjax.model.constraints",
    "constrained_acceleration": "smcjax.model.fecm",
    "constraint_force": "smcjax.model.fecm",
    "reference_control_force": "smcjax.model.fecm",
    "LagrangianSystem": "smcjax.model.mechanics",
    "MechanicalSystem": "smcjax.model.mechanics",
    "TrackingProblem": "smcjax.model.problem",
    "PAPER_EXAMPLES": "smcjax.systems",
    "PaperExample": "smcjax.systems",
    "SphericalPendulum": "smcjax.systems",
    "TriplePendulum": "smcjax.systems",
    "get_example": "smcjax.systems",
}


def __getattr__(name: str):
    """Load a re-exported name on first access (``smcjax.simulate``, ``from smcjax import simulate``)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'smcjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = ["ConfigError", "SmcjaxError", "__version__", *_LAZY]
