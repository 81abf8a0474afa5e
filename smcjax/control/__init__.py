"""Layer 2 — the compensators u(e, ė, ∫e): PID Eq. (57), sign SMC Eqs. (30)–(31), diagonal
continuous SMC Eqs. (34)–(39), matrix SMC Eqs. (42)–(48), boundary-layer, super-twisting; the
adaptive-bound SMCs of issue 23 (Eqs. (38), (47) with Γ̂(t) adapted)."""

from smcjax.control.controllers import ADAPTATION_GAINS as ADAPTATION_GAINS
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
from smcjax.control.controllers import adaptation_rate as adaptation_rate
from smcjax.control.controllers import controller_gain_keys as controller_gain_keys
from smcjax.control.controllers import make_controller as make_controller
from smcjax.control.controllers import sliding_surface as sliding_surface
from smcjax.control.controllers import switching_gain as switching_gain
