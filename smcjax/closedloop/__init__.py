"""Layer 3 — one closed loop: its signals (Eqs. (7), (8), (13), (16), (17), (20)), ``simulate``
with diffrax, the metrics, and the step-stability guard."""

from smcjax.closedloop.divergence import DIVERGENCE_REASONS as DIVERGENCE_REASONS
from smcjax.closedloop.divergence import Divergence as Divergence
from smcjax.closedloop.divergence import check_divergence as check_divergence
from smcjax.closedloop.implementation import Implementation as Implementation
from smcjax.closedloop.metrics import METRIC_INFO as METRIC_INFO
from smcjax.closedloop.metrics import Metrics as Metrics
from smcjax.closedloop.sampled import SampledSimulationResult as SampledSimulationResult
from smcjax.closedloop.sampled import simulate_sampled as simulate_sampled
from smcjax.closedloop.settings import SolverSettings as SolverSettings
from smcjax.closedloop.signals import ClosedLoopState as ClosedLoopState
from smcjax.closedloop.signals import Signals as Signals
from smcjax.closedloop.signals import closed_loop_signals as closed_loop_signals
from smcjax.closedloop.signals import initial_state as initial_state
from smcjax.closedloop.simulate import STATUS_NAMES as STATUS_NAMES
from smcjax.closedloop.simulate import SimulationResult as SimulationResult
from smcjax.closedloop.simulate import Trajectory as Trajectory
from smcjax.closedloop.simulate import simulate as simulate
from smcjax.closedloop.stability import StabilityReport as StabilityReport
from smcjax.closedloop.stability import StepStabilityWarning as StepStabilityWarning
from smcjax.closedloop.stability import check_step as check_step
from smcjax.closedloop.tableau import Tableau as Tableau
from smcjax.closedloop.tableau import tableau_of as tableau_of
