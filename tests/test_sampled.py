"""The sampled-data closed loop (issue 21): NumPy reference, Ts -> 0 limit, divergence at 1 kHz,
saturation, noise reproducibility, errors, vmap == loop, gradients, the CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax as s
from smcjax.batch.sampled import simulate_sampled_batch_from_params
from smcjax.cli.main import main as cli_main
from smcjax.closedloop.implementation import Implementation
from smcjax.closedloop.sampled import simulate_sampled
from smcjax.errors import ConfigError
from tests.reference_sampled_numpy import run_sampled

EX = s.get_example("spherical-pendulum")
TS, T1, DT = 5e-4, 0.05, 1e-4  # n_sub = 5 sub-steps per period, 100 samples
PID = s.make_controller("pid", EX.gains["pid"])
DSMC = s.make_controller("diag-smc", EX.gains["diag-smc"])
KEYS = ["max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control", "total_variation",
        "integral_squared_error", "final_abs_error", "max_uncertainty_inf_norm", "final_constraint_residual"]
BUILD = s.example_builder(EX)
PARAMS = {"m": jnp.array([6.0, 5.5, 6.5]), "cd": jnp.array([0.47, 0.5, 0.6])}


@pytest.fixture(scope="module")
def problem():
    return EX.problem()


# --- the independent NumPy reference ------------------------------------------------------------

@pytest.mark.parametrize("name, ref_kw, impl_kw", [
    ("diag-smc", {}, {}),
    ("pid", dict(force_limit=3.0), dict(force_limit=3.0)),  # saturates x and z
    ("pid", dict(delay_samples=1), dict(delay=TS)),  # one sample of computation delay
])
def test_matches_independent_numpy_reference(problem, name, ref_kw, impl_kw):
    gains = EX.gains[name]
    want = run_sampled(name, gains, Ts=TS, t1=T1, n_sub=5, **ref_kw)
    impl = Implementation(TS, **impl_kw)
    got = s.simulate(problem, s.make_controller(name, gains), t1=T1, dt=DT, implementation=impl)
    d = got.metrics.to_dict()
    # measured: <= 2e-10 relative (the same DP5 sub-steps; round-off amplified by the loop)
    for key in KEYS:
        np.testing.assert_allclose(d[key], want[key], rtol=1e-6, atol=1e-14, err_msg=key)
    np.testing.assert_array_equal(np.asarray(got.saturation_fraction), want["saturation_fraction"])
    assert not bool(got.diverged)


def test_hand_checked_saturation_first_sample(problem):
    """At t0, e = ė = I = 0, so u_0 = 0 and F_0 = Q^c(t0) (Eq. (16)).  By hand from Eqs. (53)-(54) at
    q0 = (L/√2, L/2, −L/2), q̇0 = (−√2, 2, 0), L = 3, nominal m = 5, g = 9, C_D = 0.6:
    a = (−4.5879, −3.2618, −5.75), b1 = −34.5, b2 = −5.4904, k = −0.38888, Q^c = (−4.1248, −2.9166, 1.2980) N.
    A 3 N limit clips only x: F_0 = (−3, Q^c_y, Q^c_z).  Over one period the actual velocity then
    differs from the unlimited run by (F_0 − Q^c)/m_a · Ts = (1.1248/6 · Ts, 0, 0) up to O(Ts²)."""
    qc_hand = np.array([-4.1248, -2.9166, 1.2980])
    free = simulate_sampled(problem, PID, Implementation(TS), t1=TS, dt=DT)
    lim = simulate_sampled(problem, PID, Implementation(TS, force_limit=3.0), t1=TS, dt=DT)
    np.testing.assert_array_equal(np.asarray(lim.saturation_fraction), [1.0, 0.0, 0.0])
    assert float(lim.saturation_fraction_any) == 1.0
    dv = np.asarray(lim.final_state.qcd - free.final_state.qcd)
    want = (-3.0 - qc_hand[0]) / 6.0 * TS
    np.testing.assert_allclose(dv[0], want, rtol=2e-3)
    # y, z: only through the state-dependent drag, O(Ts²) (measured 1.1e-8 against dv_x = 9.4e-5)
    np.testing.assert_allclose(dv[1:], 0.0, atol=1e-3 * abs(want))
    # anti_windup="none": I_1 = Ts e_0 = 0 whether saturated or not
    np.testing.assert_array_equal(np.asarray(lim.final_state.e_int), 0.0)


def test_conditional_anti_windup_freezes_the_saturated_integral(problem):
    runs = {aw: s.simulate(problem, PID, t1=T1, dt=DT,
                           implementation=Implementation(TS, force_limit=3.0, anti_windup=aw))
            for aw in ("none", "conditional")}
    sat = np.asarray(runs["none"].saturation_fraction)
    np.testing.assert_array_equal(sat, np.asarray(runs["conditional"].saturation_fraction))
    assert sat[1] == 0.0 and sat[2] > 0.5  # y never saturates, z mostly (measured 0.89)
    i_none, i_cond = np.asarray(runs["none"].final_state.e_int), np.asarray(runs["conditional"].final_state.e_int)
    assert abs(i_cond[2]) < 1e-2 * abs(i_none[2])  # z's integral frozen (measured 1.5e-8 vs 1.6e-5)
    np.testing.assert_allclose(i_cond[1], i_none[1], rtol=1e-6)  # an unsaturated coordinate integrates


# --- Ts -> 0, and the paper's gains at 1 kHz --------------------------------------------------------

def test_sampled_loop_converges_to_the_continuous_loop_at_first_order(problem):
    """Sub-steps h = 2.5e-5 for both loops; PID, 0.1 s.  Measured slopes 0.996-1.001 (0.82-0.96 for
    the diagonal SMC, whose e relaxes at 3.3e3 /s)."""
    h, t1 = 2.5e-5, 0.1
    cont = s.simulate(problem, PID, t1=t1, dt=h)
    errs = []
    for ts in (2e-4, 1e-4):
        r = s.simulate(problem, PID, t1=t1, dt=h, implementation=Implementation(ts))
        errs.append(float(np.max(np.abs(r.final_state.qc - cont.final_state.qc))))
    slope = np.log2(errs[0] / errs[1])
    assert 0.9 < slope < 1.1, (errs, slope)
    assert errs[1] < 5e-6  # measured 1.57e-6 m at Ts = 1e-4


def test_paper_gains_diverge_at_1khz_and_pid_does_not(problem):
    im = Implementation(1e-3)
    smc = s.simulate(problem, DSMC, t1=0.2, dt=DT, implementation=im)
    assert bool(smc.diverged) and smc.status_name() == "diverged"
    assert smc.divergence_reason_name() in ("nonfinite", "error_bound")
    pid = s.simulate(problem, PID, t1=0.2, dt=DT, implementation=im)
    assert not bool(pid.diverged)
    cont = s.simulate(problem, PID, t1=0.2, dt=DT)
    # PID at 1 kHz: max|e| within 10 % of the continuous loop (measured (4.12e-4, 4.04e-4, 1.005e-3) m)
    np.testing.assert_allclose(pid.metrics.max_abs_error, cont.metrics.max_abs_error, rtol=0.1)


# --- noise --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def noisy_batch():
    im = Implementation(TS, noise={"q": 1e-5, "qd": 1e-4}, seed=7)
    return im, simulate_sampled_batch_from_params(BUILD, PARAMS, DSMC, im, t1=T1, dt=DT)


def test_noise_same_seed_is_bitwise_and_seeds_differ(noisy_batch):
    im, b = noisy_batch
    again = simulate_sampled_batch_from_params(BUILD, PARAMS, DSMC, im, t1=T1, dt=DT)
    for key in KEYS:
        np.testing.assert_array_equal(np.asarray(getattr(b.metrics, key)), np.asarray(getattr(again.metrics, key)))
    other = simulate_sampled_batch_from_params(
        BUILD, PARAMS, DSMC, Implementation(TS, noise={"q": 1e-5, "qd": 1e-4}, seed=8), t1=T1, dt=DT)
    assert not np.array_equal(np.asarray(other.metrics.max_abs_control), np.asarray(b.metrics.max_abs_control))
    # the draws get different noise streams: the same parameters in two lanes give different results
    same = simulate_sampled_batch_from_params(BUILD, {"m": jnp.array([6.0, 6.0])}, DSMC, im, t1=T1, dt=DT)
    assert not np.array_equal(np.asarray(same.metrics.max_abs_control[0]), np.asarray(same.metrics.max_abs_control[1]))


def test_noise_per_draw_results_do_not_depend_on_batch_composition(noisy_batch):
    im, b = noisy_batch
    chunked = simulate_sampled_batch_from_params(BUILD, PARAMS, DSMC, im, t1=T1, dt=DT, chunk_size=2)
    tail = simulate_sampled_batch_from_params(BUILD, {k: v[1:] for k, v in PARAMS.items()}, DSMC, im, t1=T1, dt=DT,
                                              draw_offset=1)
    for key in KEYS:
        full = np.asarray(getattr(b.metrics, key))
        np.testing.assert_allclose(np.asarray(getattr(chunked.metrics, key)), full, rtol=1e-12, atol=1e-18,
                                   err_msg=key)
        np.testing.assert_allclose(np.asarray(getattr(tail.metrics, key)), full[1:], rtol=1e-12, atol=1e-18,
                                   err_msg=key)


def test_zero_noise_is_bitwise_the_noiseless_run(problem):
    quiet = simulate_sampled(problem, DSMC, Implementation(TS), t1=T1, dt=DT)
    zero = simulate_sampled(problem, DSMC, Implementation(TS, noise={"q": 0.0, "qd": [0.0, 0.0, 0.0]}, seed=3),
                            t1=T1, dt=DT, draw_index=5)
    for key in KEYS:
        np.testing.assert_array_equal(np.asarray(getattr(zero.metrics, key)), np.asarray(getattr(quiet.metrics, key)))


def test_vmap_equals_loop_of_single_runs(noisy_batch):
    im, b = noisy_batch
    for i in range(3):
        one = simulate_sampled(EX.problem(actual={k: float(v[i]) for k, v in PARAMS.items()}), DSMC, im, t1=T1, dt=DT,
                               draw_index=i)
        for key in KEYS:
            np.testing.assert_allclose(np.asarray(getattr(b.metrics, key))[i], np.asarray(getattr(one.metrics, key)),
                                       rtol=1e-9, atol=1e-15, err_msg=key)


def test_velocity_difference_and_quantization_run(problem):
    r = simulate_sampled(problem, PID, Implementation(TS, noise={"q": 1e-6}, velocity="difference",
                                                      quantization=1e-6), t1=T1, dt=DT)
    assert not bool(r.diverged)
    assert np.all(np.asarray(r.metrics.max_abs_error) < 1e-3)


# --- gradients ------------------------------------------------------------------------------------------

def test_grad_matches_finite_differences_for_a_gain(problem):
    im = Implementation(TS, noise={"q": 1e-6})

    def loss(kd):
        m = s.simulate(problem, s.PID(kp=-1200.0, ki=-3000.0, kd=kd), t1=T1, dt=DT, implementation=im).metrics
        return jnp.sum(m.integral_squared_error) * 1e6 + jnp.sum(m.control_cost)

    g = jax.grad(loss)(-45.0)
    h = 1e-4 * 45.0
    fd = (loss(-45.0 + h) - loss(-45.0 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5)  # measured 8e-9


# --- bad inputs -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kw, match", [
    (dict(sample_period=0.0), "sample_period"),
    (dict(sample_period=1e-3, delay=-1e-3), "delay"),
    (dict(sample_period=1e-3, noise={"z": 1.0}), "noise key"),
    (dict(sample_period=1e-3, noise={"q": -1.0}), r"noise\[q\]"),
    (dict(sample_period=1e-3, velocity="estimated"), "velocity"),
    (dict(sample_period=1e-3, anti_windup="back-calculation"), "anti_windup"),
    (dict(sample_period=1e-3, force_limit=0.0), "force_limit"),
    (dict(sample_period=1e-3, rate_limit=[1.0, -1.0, 1.0]), "rate_limit"),
    (dict(sample_period=1e-3, quantization=0.0), "quantization"),
    (dict(sample_period=1e-3, seed=-1), "seed"),
    (dict(sample_period=1e-3, velocity="difference", noise={"qd": 1e-3}), "velocity='difference'"),
])
def test_bad_implementation_inputs_name_the_parameter(kw, match):
    with pytest.raises(ConfigError, match=match):
        Implementation(**kw)


def test_bad_combinations_are_refused(problem):
    with pytest.raises(ConfigError, match=r"force_limit.*shape \(3,\)"):
        simulate_sampled(problem, PID, Implementation(TS, force_limit=[1.0, 2.0]), t1=T1)
    with pytest.raises(ConfigError, match="rtol"):
        s.simulate(problem, PID, t1=T1, rtol=1e-6, atol=1e-9, implementation=Implementation(TS))
    import diffrax
    with pytest.raises(ConfigError, match="explicit"):
        s.simulate(problem, PID, t1=T1, solver=diffrax.Kvaerno5(), implementation=Implementation(TS))


def test_to_dict_and_with_sample_period():
    im = Implementation(1e-3, delay=5e-4, noise={"q[2]": 1e-5}, force_limit=[1.0, 2.0, 3.0])
    d = im.to_dict()
    assert d["sample_period"] == 1e-3 and d["delay"] == 5e-4 and d["noise"]["q"] == [0.0, 0.0, 1e-5]
    assert d["force_limit"] == [1.0, 2.0, 3.0] and d["anti_windup"] == "none"
    assert im.fractional_delay and im.delay_slots == 1
    other = im.with_sample_period(5e-4)
    assert other.sample_period == 5e-4 and not other.fractional_delay and other.delay_slots == 1
    json.dumps(d)


# --- the CLI --------------------------------------------------------------------------------------------------

def test_cli_run_sample_period_1e3_exits_1_diverged(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = cli_main(["run", "spherical-pendulum", "--sample-period", "1e-3", "--t1", "0.2", "--json", str(out)])
    assert rc == 1
    d = json.loads(out.read_text())
    assert d["diverged"] and d["solver"]["status"] == "diverged" and d["divergence_reason"] != "none"
    assert d["implementation"]["sample_period"] == 1e-3
    assert "DIVERGED" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--delay", "1e-3"], "--delay needs --sample-period"),
    (["--sample-period", "-1"], "--sample-period"),
    (["--sample-period", "1e-3", "--noise", "z=1"], "noise key"),
    (["--sample-period", "1e-3", "--force-limit", "1,x"], "--force-limit"),
    (["--sample-period", "1e-3", "--anti-windup", "conditional", "--force-limit", "0"], "--force-limit"),
])
def test_cli_implementation_option_errors_exit_2(argv, match, capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main(["run", "spherical-pendulum", "--t1", "0.01", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error" in err and match in err, err


@pytest.mark.slow
def test_cli_sample_rate_writes_json_and_figure(tmp_path):
    rc = cli_main(["sample-rate", "spherical-pendulum", "--t1", "0.3", "--spread", "m=0.1", "--draws", "3",
                   "--sample-period", "4e-4", "--bisection-rtol", "0.1", "--out", str(tmp_path)])
    d = json.loads((tmp_path / "sample_rate.json").read_text())
    assert rc == 0
    assert 4e-4 <= d["max_sample_period"] <= 8e-4
    assert len(d["per_draw"]["lower"]) == 3 and all(x >= d["max_sample_period"] for x in d["per_draw"]["lower"])
    for rec in d["tried"]:
        lo, hi = rec["ci95"]
        assert 0.0 <= lo <= rec["fraction"] <= hi <= 1.0
    assert d["criterion"]["factor"] == 2.0
    assert (tmp_path / "sample_rate.png").stat().st_size > 1000


def test_batched_fractional_delay_matches_single_runs():
    """A delay drawn per draw (traced, so the history is sized by max_delay): each lane equals its own run."""
    import equinox as eqx

    delays = jnp.array([0.0, 2e-4, 7e-4])
    ims = eqx.filter_vmap(lambda d: Implementation(TS, delay=d, max_delay=1e-3))(delays)
    params = {"m": jnp.array([6.0, 6.0, 6.0])}
    b = simulate_sampled_batch_from_params(BUILD, params, PID, ims, t1=T1, dt=DT, batch_implementation=True)
    for i, d in enumerate(np.asarray(delays)):
        one = simulate_sampled(EX.problem(), PID, Implementation(TS, delay=float(d), max_delay=1e-3), t1=T1, dt=DT,
                               draw_index=i)
        np.testing.assert_allclose(np.asarray(b.metrics.max_abs_error[i]), np.asarray(one.metrics.max_abs_error),
                                   rtol=1e-9)
    # a longer delay gives a larger error (measured monotone)
    assert np.all(np.diff(np.max(np.asarray(b.metrics.max_abs_error), axis=1)) > 0)
