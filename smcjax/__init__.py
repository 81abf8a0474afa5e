"""smcjax: differentiable FECM reference control + continuous sliding-mode compensators in JAX.

Implements Cho, Wanichanon & Udwadia (2018), *Continuous sliding mode controllers for
multi-input multi-output systems*, Nonlinear Dynamics.  Importing smcjax changes no global JAX
configuration; enable float64 yourself with ``jax.config.update("jax_enable_x64", True)``.
"""

from smcjax._version import __version__ as __version__
from smcjax.batch import example_builder as example_builder
from smcjax.batch import simulate_batch as simulate_batch
from smcjax.closedloop.implementation import Implementation as Implementation
from smcjax.closedloop.metrics import METRIC_INFO as METRIC_INFO
from smcjax.closedloop.metrics import Metrics as Metrics
from smcjax.closedloop.signals import ClosedLoopState as ClosedLoopState
from smcjax.closedloop.signals import closed_loop_signals as closed_loop_signals
from smcjax.closedloop.simulate import STATUS_NAMES as STATUS_NAMES
from smcjax.closedloop.simulate import SimulationResult as SimulationResult
from smcjax.closedloop.simulate import Trajectory as Trajectory
from smcjax.closedloop.sampled import SampledSimulationResult as SampledSimulationResult
from smcjax.closedloop.sampled import simulate_sampled as simulate_sampled
from smcjax.closedloop.simulate import simulate as simulate
from smcjax.control.controllers import CONTROLLERS as CONTROLLERS
from smcjax.control.controllers import PID as PID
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
from smcjax.errors import ConfigError as ConfigError
from smcjax.errors import SmcjaxError as SmcjaxError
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
