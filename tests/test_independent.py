"""smcjax.simulate against the independent NumPy implementation in tests/reference_numpy.py."""

import numpy as np
import pytest

import smcjax as s
from tests import reference_numpy as ref

EX = s.get_example("spherical-pendulum")

# Agreement tolerances: both integrate the same ODE with the same DP5 tableau and step, so they
# differ by round-off amplified by the closed loop (measured: ≤ 4e-9 relative over these short
# horizons, ≤ 3e-10 for diag-smc).  A discrete D_i / sgn switch could flip on a round-off
# difference at some step; the margins below leave room for that, and are still far below any
# modelling error (a 1 % change in any parameter moves these metrics by > 1e-3).
TOL = {"diag-smc": 1e-7, "pid": 1e-9, "sign-smc": 1e-6}
KEYS = ["max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
        "integral_squared_error", "final_abs_error", "max_uncertainty_inf_norm",
        "final_constraint_residual"]


def _compare(name, t1):
    gains = EX.gains[name]
    got = s.simulate(EX.problem(), s.make_controller(name, gains), t1=t1, dt=1e-4).metrics.to_dict()
    want = ref.run(name, gains, t1=t1)
    for key in KEYS:
        np.testing.assert_allclose(got[key], want[key], rtol=TOL[name], atol=1e-12, err_msg=key)
    np.testing.assert_allclose(got["total_variation"], want["total_variation"], rtol=TOL[name])


@pytest.mark.parametrize("name", ["diag-smc", "pid"])
def test_simulate_matches_numpy_reference_short(name):
    _compare(name, t1=0.3)


def test_sign_smc_matches_numpy_reference_short():
    _compare("sign-smc", t1=0.1)


@pytest.mark.slow
def test_simulate_matches_numpy_reference_full_horizon():
    _compare("diag-smc", t1=10.0)


def test_reference_detects_a_parameter_change():
    """The comparison can fail: a 1 % heavier actual bob is visible in every metric."""
    gains = EX.gains["diag-smc"]
    got = s.simulate(EX.problem(actual={"m": 6.06}), s.make_controller("diag-smc", gains),
                     t1=0.3, dt=1e-4).metrics.to_dict()
    want = ref.run("diag-smc", gains, t1=0.3)
    assert abs(got["max_abs_error"][2] / want["max_abs_error"][2] - 1) > 1e-3
