"""smcjax: differentiable FECM reference control + continuous sliding-mode compensators in JAX.

Implements Cho, Wanichanon & Udwadia (2018), *Continuous sliding mode controllers for
multi-input multi-output systems*, Nonlinear Dynamics.  Importing smcjax changes no global JAX
configuration; enable float64 yourself with ``jax.config.update("jax_enable_x64", True)``.
"""

from smcjax.constraints import Constraint as Constraint
from smcjax.constraints import ConstraintSet as ConstraintSet
from smcjax.constraints import HolonomicConstraint as HolonomicConstraint
from smcjax.constraints import NonholonomicConstraint as NonholonomicConstraint
from smcjax.controllers import CONTROLLERS as CONTROLLERS
from smcjax.controllers import PID as PID
from smcjax.controllers import BoundaryLayerSMC as BoundaryLayerSMC
from smcjax.controllers import Controller as Controller
from smcjax.controllers import CubicSwitching as CubicSwitching
from smcjax.controllers import DiagonalSMC as DiagonalSMC
from smcjax.controllers import LinearSwitching as LinearSwitching
from smcjax.controllers import MatrixSMC as MatrixSMC
from smcjax.controllers import NoControl as NoControl
from smcjax.controllers import SignSMC as SignSMC
from smcjax.controllers import SuperTwistingSMC as SuperTwistingSMC
from smcjax.controllers import TanhSwitching as TanhSwitching
from smcjax.controllers import make_controller as make_controller
from smcjax.controllers import sliding_surface as sliding_surface
from smcjax.controllers import switching_gain as switching_gain
from smcjax.fecm import constrained_acceleration as constrained_acceleration
from smcjax.fecm import constraint_force as constraint_force
from smcjax.fecm import reference_control_force as reference_control_force
from smcjax.mechanics import LagrangianSystem as LagrangianSystem
from smcjax.mechanics import MechanicalSystem as MechanicalSystem
from smcjax.metrics import METRIC_INFO as METRIC_INFO
from smcjax.metrics import Metrics as Metrics
from smcjax.simulate import STATUS_NAMES as STATUS_NAMES
from smcjax.simulate import ClosedLoopState as ClosedLoopState
from smcjax.simulate import SimulationResult as SimulationResult
from smcjax.simulate import TrackingProblem as TrackingProblem
from smcjax.simulate import Trajectory as Trajectory
from smcjax.simulate import closed_loop_signals as closed_loop_signals
from smcjax.simulate import simulate as simulate
from smcjax.systems import PAPER_EXAMPLES as PAPER_EXAMPLES
from smcjax.systems import PaperExample as PaperExample
from smcjax.systems import SphericalPendulum as SphericalPendulum
from smcjax.systems import TriplePendulum as TriplePendulum
from smcjax.systems import get_example as get_example

__version__ = "0.1.0"
from smcjax.batch import example_builder as example_builder
from smcjax.batch import simulate_batch as simulate_batch
