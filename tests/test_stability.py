"""Step-stability guard (smcjax.closedloop.stability): solver limits, closed-loop rates, divergence, CLI."""

import math
import warnings

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from smcjax.batch.fixed_step import Tableau
from smcjax.cli import main
from smcjax.closedloop.signals import initial_state, vector_field
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import (
    StepStabilityWarning,
    acceleration_gains,
    check_step,
    dp5_real_stability_limit,
    max_stable_step,
    real_stability_limit,
    spherical_relaxation_rate,
    stability_polynomial,
)
from smcjax.control.controllers import make_controller
from smcjax.systems import get_example

RK4 = Tableau("RK4", (0.5, 0.5, 1.0), ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
              (1 / 6, 1 / 3, 1 / 3, 1 / 6), False)
SPH = get_example("spherical-pendulum")
TRI = get_example("triple-pendulum")


def sph_ctrl(**g):
    return make_controller("diag-smc", {**SPH.gains["diag-smc"], **g})


def test_solver_limits_from_the_tableau():
    c = stability_polynomial(diffrax.Dopri5())
    np.testing.assert_allclose(c, [1, 1, 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 600], rtol=1e-12)
    assert dp5_real_stability_limit() == pytest.approx(-3.3066, abs=5e-4)
    assert real_stability_limit(RK4) == pytest.approx(-2.7853, abs=5e-4)
    assert real_stability_limit(diffrax.Euler()) == pytest.approx(-2.0, abs=1e-6)
    # a complex eigenvalue pair is limited by the region off the real axis (RK4 reaches ±2.83i)
    h = max_stable_step([complex(-1e3, 1e3), complex(-1e3, -1e3)], RK4)
    assert 1e-3 < h < 2.9e-3
    with pytest.raises(ValueError, match="explicit Butcher tableau"):
        stability_polynomial(diffrax.Kvaerno5())


def test_paper_spherical_edge():
    """Γ = 20 or μ_m = 0.01 at h = 1e-4 sits just outside DP5's edge (h·λ ≈ −3.33)."""
    base = check_step(SPH, sph_ctrl(), 1e-4)
    assert base.stable and base.h_lambda.real == pytest.approx(-0.334, abs=0.002)
    for g in ({"gamma": 20.0}, {"mu_min": 0.01, "mu_max": 3.0}):
        r = check_step(SPH, sph_ctrl(**g), 1e-4)
        assert r.stable is False
        assert -3.36 < r.h_lambda.real < dp5_real_stability_limit()
        lam0 = spherical_relaxation_rate({**SPH.gains["diag-smc"], **g}, SPH.actual_params["m"])
        assert r.rate == pytest.approx(lam0, rel=0.01)  # + b/(D m_a) and the slow roots only
        assert r.suggested_dt == pytest.approx(0.8 * r.max_stable_dt)
        assert "OUTSIDE" in r.message() and "kvaerno5" in r.message()


def _jacobian_fastest(problem, controller):
    """Fastest eigenvalue of the full closed-loop Jacobian (mechanics included) at t0."""
    y0 = initial_state(problem, controller)
    fields = ("q", "qd", "qc", "qcd", "e_int")
    x0, unravel = ravel_pytree(tuple(getattr(y0, f) for f in fields))

    def f(x):
        y = y0
        for name, v in zip(fields, unravel(x), strict=True):
            y = y.__class__(**{**{k: getattr(y, k) for k in y.__dataclass_fields__}, name: v})
        d = vector_field(problem.t0, y, (problem, controller))
        return ravel_pytree(tuple(getattr(d, k) for k in fields))[0]

    lam = np.linalg.eigvals(np.asarray(jax.jit(jax.jacfwd(f))(x0)))
    return lam[np.argmax(np.abs(lam))]


@pytest.mark.parametrize("system, name, extra", [
    (SPH, "diag-smc", {"gamma": 20.0}),
    (SPH, "pid", {}),
    (TRI, "matrix-smc", {}),
    (TRI, "matrix-smc", {"gamma": 400.0, "lambda_max": 50.0}),
])
def test_rate_matches_full_jacobian(system, name, extra):
    ctrl = make_controller(name, {**system.gains[name], **extra})
    problem = system.problem()
    est = check_step(problem, ctrl, 1e-5).eigenvalue
    full = _jacobian_fastest(problem, ctrl)
    assert abs(est) == pytest.approx(abs(full), rel=0.02)


def test_gains_match_eqs_39_and_48():
    p = SPH.problem()
    M = p.nominal.mass_matrix(p.q0, 0.0)
    c = sph_ctrl(eta=3.0)
    NP, NI, ND = acceleration_gains(c, M, jnp.linalg.inv(M))
    zero = jnp.zeros(3)
    gp, gi, gd = c.pid_gains(zero, zero, zero)  # Eq. (39), D_i = μ_m at s = 0
    m = np.diag(np.asarray(M))
    for N, G in ((NP, gp), (NI, gi), (ND, gd)):
        np.testing.assert_allclose(N, np.diag(np.asarray(G) / m), rtol=1e-12)
    t = TRI.problem()
    M = t.nominal.mass_matrix(t.q0, 0.0)
    cm = make_controller("matrix-smc", TRI.gains["matrix-smc"])
    NP, NI, ND = acceleration_gains(cm, M, jnp.linalg.inv(M))
    gp, gi, gd = cm.pid_gains(zero, zero)  # Eq. (48), ρ = λ_M Γ/ε + η ≈ 1.2e5
    assert -float(gd[0]) == pytest.approx(30 * 40 / 1e-2 + 50)
    Minv = np.linalg.inv(np.asarray(M))
    for N, G in ((NP, gp), (NI, gi), (ND, gd)):
        np.testing.assert_allclose(N, Minv @ np.diag(np.asarray(G)), rtol=1e-10)


def test_bounds_and_configurations_take_the_worst_case():
    ctrl = make_controller("matrix-smc", TRI.gains["matrix-smc"])
    nominal = check_step(TRI, ctrl, 1e-5)
    lighter = check_step(TRI, ctrl, 1e-5, bounds={"m1": (0.99, 1.21), "m2": (1.62, 1.98),
                                                   "m3": (2.97, 3.63)})
    assert lighter.rate > nominal.rate
    assert lighter.worst_case["params"] == {"m1": 0.99, "m2": 1.62, "m3": 2.97}
    torus = check_step(TRI, ctrl, 1e-5, configurations="angles")
    assert torus.rate > 2.5 * nominal.rate  # M_a⁻¹ is largest near aligned links
    assert torus.max_stable_dt < 2e-5  # the paper gains need explicit steps ≈ 1e-5
    high = check_step(TRI, make_controller("matrix-smc", {**TRI.gains["matrix-smc"], "gamma": 400.0,
                                                          "lambda_max": 50.0}), 1e-5,
                      configurations="angles")
    assert high.stable is False and high.max_stable_dt < 1.5e-6


def test_not_assessed_cases():
    r = check_step(SPH, sph_ctrl(gamma=20.0), 1e-4, diffrax.Kvaerno5())
    assert r.stable is None and "implicit" in r.note
    r = check_step(SPH, make_controller("sign-smc", SPH.gains["sign-smc"]), 1e-4)
    assert r.stable is None and "sgn" in r.note
    assert check_step(SPH, sph_ctrl(), None).stable is None
    with pytest.raises(ValueError, match="dt must be > 0"):
        check_step(SPH, sph_ctrl(), -1.0)
    with pytest.raises(ValueError, match="no parameter"):
        check_step(SPH, sph_ctrl(), 1e-4, bounds={"mass": (1, 2)})


def test_estimate_predicts_divergence():
    """Γ with h·λ 3 % inside DP5's edge converges; 3 % outside diverges (same compiled run)."""
    problem = SPH.problem()
    dt = 1e-4
    unit = check_step(problem, sph_ctrl(gamma=1.0), dt)
    # λ is affine in Γ: λ(Γ) = Γ a + c; solve h λ(Γ) = 0.97 / 1.03 × limit
    two = check_step(problem, sph_ctrl(gamma=2.0), dt)
    a = two.rate - unit.rate
    c = unit.rate - a
    lim = -unit.real_limit
    g_in = (0.97 * lim / dt - c) / a
    g_out = (1.03 * lim / dt - c) / a
    assert check_step(problem, sph_ctrl(gamma=g_in), dt).stable
    assert check_step(problem, sph_ctrl(gamma=g_out), dt).stable is False
    with warnings.catch_warnings():
        warnings.simplefilter("error", StepStabilityWarning)
        ok = simulate(problem, sph_ctrl(gamma=g_in), t1=1.0, dt=dt)
    with pytest.warns(StepStabilityWarning, match="OUTSIDE"):
        bad = simulate(problem, sph_ctrl(gamma=g_out), t1=1.0, dt=dt)
    assert not bool(ok.diverged)
    assert float(jnp.max(ok.metrics.max_abs_error)) < 1e-4
    assert bool(bad.diverged)


def test_cli_refuses_unstable_step(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["run", "spherical-pendulum", "--gain", "gamma=20", "--t1", "0.01"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "OUTSIDE" in err and "--force" in err and "step <=" in err
    # the suggested step is accepted
    sug = float(err.split("step <= ")[1].split(" s")[0])
    assert sug < 1e-4 and math.isfinite(sug)
    # a sweep's uncertainty box makes the paper's Γ = 2 fine but a fixed 1e-4 triple step not
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "triple-pendulum", "--dt", "1e-4", "--draws", "2", "--t1", "0.01",
              "--out", str(tmp_path / "s"), "--no-progress"])
    assert exc.value.code == 2
    assert not (tmp_path / "s").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", StepStabilityWarning)
        rc = main(["run", "spherical-pendulum", "--gain", "gamma=20", "--t1", "0.01", "--force"])
    assert rc in (0, 1)
    assert "--force: running anyway" in capsys.readouterr().err
