"""The adaptive-bound SMCs of issue 23: Eqs. (38)/(47) with Γ (λ_M Γ) replaced by an adapted Γ̂(t).

Cheap by design (short horizons, module-scoped set-ups): the adapted gain's ODE against closed forms
and a hand integration along a saved closed-loop trajectory, the projection bounds along a run,
jax.grad w.r.t. adapt_rate against central differences, no recompilation on new gain values, the
gain checks, and the CLI on both paper systems.
"""

import json
import logging
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax as s
from smcjax.control.controllers import adaptation_rate
from smcjax.errors import ConfigError

SPH = s.get_example("spherical-pendulum")
TRI = s.get_example("triple-pendulum")
ADIAG = SPH.gains["adaptive-diag-smc"]
AMAT = SPH.gains["adaptive-matrix-smc"]
T1, DT = 0.05, 1e-4


@pytest.fixture(scope="module")
def problem():
    return SPH.problem()


# --- the adaptation law on a scripted s(t) -------------------------------------------------------

def _scripted_theta(ctrl, s_of_t, t1, h):
    """θ(t1) by forward Euler at step h of the controller's own ż, with s(t) scripted through ė
    (e = ∫e = 0, so s = ė, Eq. (24))."""
    n = 3
    M = jnp.eye(n)

    def step(z, t):
        sv = s_of_t(t)
        _, zd = ctrl(jnp.zeros(n), sv, jnp.zeros(n), M, M, z)
        return z + h * zd, None

    ts = jnp.arange(round(t1 / h)) * h
    z, _ = jax.lax.scan(step, ctrl.init_state(n), ts)
    return float(ctrl.adapted_gain(z))


def test_growth_decay_and_projection_match_the_closed_form():
    """Piecewise-constant ‖s‖∞: growth κS (S ≥ 2δ), decay κS(S − δ)/δ (S < δ), then Γ_max."""
    eps, band, kappa = 1e-3, 0.5, 2e3
    delta = band * eps
    ctrl = s.AdaptiveDiagonalSMC(**{**ADIAG, "eps": eps, "band": band, "adapt_rate": kappa, "gamma0": 1.0,
                                    "gamma_min": 0.1, "gamma_max": 5.0})
    big, small = 4 * delta, 0.25 * delta  # ‖s‖∞ in the growth region, then inside the band

    def s_of_t(t):
        level = jnp.where(t < 0.2, big, small)
        return jnp.array([0.3, -1.0, 0.5]) * level  # ‖s‖∞ = level (the y component)

    h = 1e-5
    got = _scripted_theta(ctrl, s_of_t, 0.3, h)
    want = 1.0 + kappa * big * 0.2 + kappa * small * (small - delta) / delta * 0.1
    assert got == pytest.approx(want, rel=1e-6)
    # long enough growth hits the projection bound Γ_max and stays there
    assert _scripted_theta(ctrl, lambda t: jnp.full(3, big), 1.5, 1e-4) == pytest.approx(5.0, abs=0.0)
    # long enough decay stops at Γ_min
    assert _scripted_theta(ctrl, lambda t: jnp.full(3, small), 30.0, 1e-3) == pytest.approx(0.1, abs=0.0)


def test_leakage_matches_the_exponential_closed_form():
    """θ̇ = κS − σ_l(θ − Γ_min) at constant S ≥ 2δ: θ* + (θ0 − θ*) e^{−σ_l t}, θ* = Γ_min + κS/σ_l."""
    kappa, leak, S, gmin, g0 = 1e3, 20.0, 4e-3, 0.2, 0.5
    ctrl = s.AdaptiveDiagonalSMC(**{**ADIAG, "adapt_rate": kappa, "leak": leak, "gamma0": g0, "gamma_min": gmin,
                                    "gamma_max": 100.0})
    t1 = 0.1
    got = _scripted_theta(ctrl, lambda t: jnp.full(3, S), t1, 1e-6)
    star = gmin + kappa * S / leak
    assert got == pytest.approx(star + (g0 - star) * math.exp(-leak * t1), rel=1e-4)


def test_adaptation_rate_is_continuous_at_the_band_edges():
    """sat((‖s‖∞ − δ)/δ) instead of sgn: no jump at ‖s‖∞ = δ or 2δ (Lipschitz field, smooth gradients)."""
    eps, band = 1e-3, 0.5
    delta = band * eps
    r = lambda sn: float(adaptation_rate(1.0, jnp.array([sn]), eps, 1.0, band, 0.0, 10.0, 0.0))  # noqa: E731
    for edge in (delta, 2 * delta):
        assert abs(r(edge * (1 + 1e-9)) - r(edge * (1 - 1e-9))) < 1e-9
    assert r(delta) == 0.0 and r(0.5 * delta) < 0.0 < r(3 * delta)


# --- in the closed loop --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def saved_run(problem):
    ctrl = s.make_controller("adaptive-diag-smc", ADIAG)
    ts = jnp.linspace(0.0, T1, round(T1 / DT) + 1)
    return ctrl, s.simulate(problem, ctrl, t1=T1, dt=DT, save_ts=ts)


def test_closed_loop_gain_matches_a_hand_integration_of_the_saved_trajectory(saved_run):
    """Γ̂(t1) of the run = NumPy Euler of θ̇ (Plestan et al. 2010 law) along the run's own s(t)."""
    ctrl, r = saved_run
    tr = r.trajectory
    e, ed = np.asarray(tr.e), np.asarray(tr.e_dot)
    e_int = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (e[1:] + e[:-1]) * DT, axis=0)])
    sv = ed + ADIAG["b"] * e + ADIAG["k"] * e_int
    delta = ADIAG.get("band", 0.5) * ADIAG["eps"]
    theta = ADIAG["gamma0"]
    for k in range(len(sv) - 1):
        sn = np.max(np.abs(0.5 * (sv[k] + sv[k + 1])))  # midpoint rule
        rate = ADIAG["adapt_rate"] * sn * np.clip((sn - delta) / delta, -1, 1)
        if not ((theta >= ADIAG["gamma_max"] and rate > 0) or (theta <= 0.0 and rate < 0)):
            theta += DT * rate
    got = float(r.metrics.adapted_gain_final)
    assert got > ADIAG["gamma0"] * 2  # it did adapt
    assert got == pytest.approx(theta, rel=2e-3)
    assert float(r.metrics.adapted_gain_max) >= got - 1e-12


def test_bounds_respected_along_runs(problem):
    """Γ̂ stays in [Γ_min, Γ_max] on every engine; a fast rate reaches Γ_max exactly."""
    ctrl = s.make_controller("adaptive-diag-smc", {**ADIAG, "adapt_rate": 1e7, "gamma_max": 0.8, "gamma_min": 0.2})
    res = s.simulate(problem, ctrl, t1=T1, dt=DT)
    assert float(res.metrics.adapted_gain_max) == pytest.approx(0.8, abs=1e-12)
    assert 0.2 <= float(res.metrics.adapted_gain_final) <= 0.8
    p = {"m": jnp.array([6.0, 4.8]), "g": jnp.array([9.81, 9.0]), "cd": jnp.array([0.47, 0.6])}
    for kw in ({"dt": DT, "method": "fixed-step"}, {"rtol": 1e-7, "atol": 1e-10, "method": "adaptive"}):
        b = s.simulate_batch(s.example_builder(SPH), p, ctrl, t1=T1, **kw)
        assert np.all(np.asarray(b.metrics.adapted_gain_max) <= 0.8 + 1e-12), kw
        assert np.all(np.asarray(b.metrics.adapted_gain_final) >= 0.2 - 1e-12), kw
        assert not bool(np.any(b.diverged)), kw


def test_fixed_laws_report_their_bound_and_the_sampled_loop_adapts(problem):
    """adapted_gain_* of diag-smc is Γ (matrix-smc λ_M Γ); the sampled loop advances Γ̂ by forward Euler."""
    r = s.simulate(problem, s.make_controller("diag-smc", SPH.gains["diag-smc"]), t1=0.01, dt=DT)
    assert float(r.metrics.adapted_gain_max) == float(r.metrics.adapted_gain_final) == 2.0
    impl = s.Implementation(sample_period=1e-4)
    ctrl = s.make_controller("adaptive-diag-smc", ADIAG)
    rs = s.simulate(problem, ctrl, t1=T1, dt=DT, implementation=impl)
    rc = s.simulate(problem, ctrl, t1=T1, dt=DT)
    assert not bool(rs.diverged)
    assert float(rs.metrics.adapted_gain_final) == pytest.approx(float(rc.metrics.adapted_gain_final), rel=0.05)


def test_grad_wrt_adapt_rate_matches_central_differences(problem):
    def loss(kappa):
        ctrl = s.AdaptiveDiagonalSMC(**{**ADIAG, "adapt_rate": kappa})
        m = s.simulate(problem, ctrl, t1=T1, dt=DT).metrics
        return jnp.sum(m.integral_squared_error) * 1e9

    x0 = float(ADIAG["adapt_rate"])
    g = jax.grad(loss)(x0)
    h = 1e-3 * x0
    fd = (loss(x0 + h) - loss(x0 - h)) / (2 * h)
    assert float(g) < 0  # a faster adaptation lowers the error here
    np.testing.assert_allclose(g, fd, rtol=1e-3)


def test_no_recompile_on_new_gain_values(problem, caplog):
    ctrl = s.make_controller("adaptive-matrix-smc", AMAT)
    s.simulate(problem, ctrl, t1=0.01, dt=DT)  # warm
    new = s.make_controller("adaptive-matrix-smc", {**AMAT, "adapt_rate": 3e4, "gamma0": 5.0, "gamma_max": 50.0,
                                                    "band": 0.3, "leak": 1.0})
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        r = s.simulate(problem, new, t1=0.01, dt=DT)
        jax.block_until_ready(r.metrics.max_abs_error)
    compiles = [m for m in caplog.messages if m.startswith("Compiling")]
    assert compiles == [], compiles


# --- checks --------------------------------------------------------------------------------------

@pytest.mark.parametrize("key, value, needle", [
    ("adapt_rate", -1.0, "'adapt_rate'"), ("gamma_max", 0.0, "'gamma_max'"), ("gamma0", 50.0, "'gamma0'"),
    ("gamma_min", 20.0, "gamma_min < gamma_max"), ("band", 1.5, "'band'"), ("leak", -0.1, "'leak'"),
    ("eps", 0.0, "'eps'"), ("mu_max", 0.05, "mu_min < mu_max"),
])
def test_gains_are_checked_early(key, value, needle):
    with pytest.raises(ConfigError, match=needle):
        s.make_controller("adaptive-diag-smc", {**ADIAG, key: value})


def test_adaptation_gains_must_be_scalars():
    ctrl = s.make_controller("adaptive-matrix-smc", {**AMAT, "gamma0": [1.0, 2.0, 3.0], "gamma_max": 100.0})
    with pytest.raises(ConfigError, match="'gamma0' must be a scalar"):
        ctrl.check_dimension(3)


def test_stability_guard_linearises_at_gamma_max():
    """The step guard sees the stiffest gain Γ_max, not Γ̂(0): at h = 1e-4 a Γ_max of 100 (rate ≈
    Γ_max/(ε μ_m m_a) ≈ 2e5 /s) is flagged though Γ̂(0) = 0.2 alone would be stable."""
    from smcjax.closedloop.stability import check_step

    ok = check_step(SPH.problem(), s.make_controller("adaptive-diag-smc", ADIAG), DT)
    bad = check_step(SPH.problem(), s.make_controller("adaptive-diag-smc", {**ADIAG, "gamma_max": 100.0}), DT)
    assert ok.stable and not bad.stable


# --- the CLI on both paper systems ---------------------------------------------------------------

@pytest.mark.parametrize("system", ["spherical-pendulum",
                                    pytest.param("triple-pendulum", marks=pytest.mark.slow)])  # ~20 s each
@pytest.mark.parametrize("controller", ["adaptive-diag-smc", "adaptive-matrix-smc"])
def test_cli_run(tmp_path, system, controller):
    out = tmp_path / "r.json"
    p = subprocess.run([sys.executable, "-m", "smcjax.cli", "run", system, "--controller", controller,
                        "--t1", "0.02", "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "adapted_gain_max/final" in p.stdout
    m = json.loads(out.read_text())
    g = s.get_example(system).gains[controller]
    assert g.get("gamma_min", 0.0) <= m["adapted_gain_final"] <= m["adapted_gain_max"] <= g["gamma_max"]
    assert m["adapted_gain_max"] >= g["gamma0"]  # (it may decay below Γ̂(0) inside the band)
