"""smcjax: differentiable FECM reference control + continuous sliding-mode compensators in JAX.

Implements Cho, Wanichanon & Udwadia (2018), *Continuous sliding mode controllers for
multi-input multi-output systems*, Nonlinear Dynamics.  Importing smcjax changes no global JAX
configuration; enable float64 yourself with ``jax.config.update("jax_enable_x64", True)``.
"""

from smcjax.constraints import (
    Constraint as Constraint,
    ConstraintSet as ConstraintSet,
    HolonomicConstraint as HolonomicConstraint,
    NonholonomicConstraint as NonholonomicConstraint,
)
from smcjax.controllers import (
    CONTROLLERS as CONTROLLERS,
    PID as PID,
    BoundaryLayerSMC as BoundaryLayerSMC,
    Controller as Controller,
    CubicSwitching as CubicSwitching,
    DiagonalSMC as DiagonalSMC,
    LinearSwitching as LinearSwitching,
    MatrixSMC as MatrixSMC,
    NoControl as NoControl,
    SignSMC as SignSMC,
    SuperTwistingSMC as SuperTwistingSMC,
    TanhSwitching as TanhSwitching,
    make_controller as make_controller,
    sliding_surface as sliding_surface,
    switching_gain as switching_gain,
)
from smcjax.fecm import (
    constrained_acceleration as constrained_acceleration,
    constraint_force as constraint_force,
    reference_control_force as reference_control_force,
)
from smcjax.mechanics import (
    LagrangianSystem as LagrangianSystem,
    MechanicalSystem as MechanicalSystem,
)
from smcjax.metrics import METRIC_INFO as METRIC_INFO, Metrics as Metrics
from smcjax.simulate import (
    STATUS_NAMES as STATUS_NAMES,
    ClosedLoopState as ClosedLoopState,
    SimulationResult as SimulationResult,
    Trajectory as Trajectory,
    TrackingProblem as TrackingProblem,
    closed_loop_signals as closed_loop_signals,
    simulate as simulate,
)
from smcjax.systems import (
    PAPER_EXAMPLES as PAPER_EXAMPLES,
    PaperExample as PaperExample,
    SphericalPendulum as SphericalPendulum,
    TriplePendulum as TriplePendulum,
    get_example as get_example,
)

__version__ = "0.1.0"
from smcjax.batch import example_builder as example_builder, simulate_batch as simulate_batch
