"""Gain tuning (smcjax.studies.tune): AD gradients vs central finite differences, descent, valid gains.

Small problems only (2 draws, 0.2 s horizon, dt = 2e-4): one value_and_grad compile is shared by
the tests through the module-scoped ``tuned`` fixture.
"""

import dataclasses
import json
import math
import shlex
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax import cli
from smcjax.batch.dispatch import FORWARD_MODE_MAX_INPUTS, plan_gradients
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.studies.tune import (
    GainParametrisation,
    LossSpec,
    WorstCaseAdversary,
    combine_loss,
    make_batch_loss,
    reduce_draws,
    reference_scales,
    s_gain,
    sample_draws,
    training_plan,
    tune,
)
from smcjax.studies.tune.evaluation import heldout_settings, tune_and_evaluate
from smcjax.systems import get_example

SYSTEM = "spherical-pendulum"
SIM = dict(t1=0.2, dt=2e-4)
CAP = 5e4


@pytest.fixture(scope="module")
def tuned():
    spec = LossSpec(weights={"ise": 1.0, "effort": 0.1})
    # η = 2000 (paper: 0) so that dL/dθ_η is large enough to compare with finite differences
    return tune(SYSTEM, "diag-smc", draws=2, steps=3, lr=0.2, loss=spec, seed=3,
                initial_gains={"eta": 2000.0}, max_s_gain=CAP, **SIM), spec


def test_short_optimisation_lowers_the_loss(tuned):
    res, _ = tuned
    losses = [h["loss"] for h in res.history]
    assert all(h["accepted"] for h in res.history)
    assert losses[0] == pytest.approx(1.1, rel=1e-6)  # normalised: ise 1 + 0.1 effort 1
    assert losses[-1] < 0.8 * losses[0]
    assert all(b < a for a, b in zip(losses, losses[1:], strict=False))
    # the effort constraint is respected (within the penalty's slack)
    assert res.history[-1]["effort_ratio"] < 1.0 + 1e-2
    assert res.seconds_per_step > 0 and res.peak_rss_mb > 0


def test_batch_loss_gradient_matches_central_differences(tuned):
    """dL/dθ from reverse-mode AD through diffrax == central FD, for each tuned gain (smooth loss)."""
    res, spec = tuned
    param = GainParametrisation("diag-smc", res.tuned,
                                {k: v for k, v in res.initial_gains.items() if k not in res.tuned},
                                CAP)
    theta0 = param.theta({k: res.initial_gains[k] for k in res.tuned})
    draws = sample_draws(SYSTEM, 2, 3)
    loss = make_batch_loss(SYSTEM, param, spec, res.scales, sim_kwargs=SIM)
    f = jax.jit(lambda th: loss(th, draws)[0])
    assert float(f(theta0)) == pytest.approx(res.history[0]["loss"], rel=1e-8)
    # h = 1e-3 in log-space: truncation error ~1e-6 relative.  Much smaller h (1e-6) picks up the
    # tiny jumps of the discrete map where a D_i switch (Eq. (35)) or |u| changes branch at some
    # solver stage (the loss is piecewise smooth), and the FD quotient gets noisy (~1e-4).
    h = 1e-3
    for name in res.tuned:
        plus = {**theta0, name: theta0[name] + h}
        minus = {**theta0, name: theta0[name] - h}
        fd = (float(f(plus)) - float(f(minus))) / (2 * h)
        ad = res.history[0]["grad"][name]
        assert ad == pytest.approx(fd, rel=2e-4, abs=1e-9), name
    # not a vacuous check: the gradient is far from zero for b and eps
    for name in res.tuned:
        assert abs(res.history[0]["grad"][name]) > 1e-3, name


def test_fixed_step_training_runs_on_the_kernel_and_matches_the_diffrax_gradient(tuned):
    """A fixed-step set-up trains on the fixed-step kernel (reverse mode, its vmapped loop); its
    gradient is that of the same discrete scheme as the old diffrax path (measured ~1e-12)."""
    res, spec = tuned
    eng = res.settings["engine"]
    assert (eng["engine"], eng["method"], eng["gradients"]) == ("fixed-step", "dopri5", "reverse")
    assert "fixed step" in eng["reason"]
    param = GainParametrisation("diag-smc", res.tuned,
                                {k: v for k, v in res.initial_gains.items() if k not in res.tuned}, CAP)
    theta0 = param.theta({k: res.initial_gains[k] for k in res.tuned})
    loss = make_batch_loss(SYSTEM, param, spec, res.scales, sim_kwargs={**SIM, "method": "diffrax"})
    (value, _), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(theta0, sample_draws(SYSTEM, 2, 3))
    assert float(value) == pytest.approx(res.history[0]["loss"], rel=1e-10)
    for name in res.tuned:
        assert float(grad[name]) == pytest.approx(res.history[0]["grad"][name], rel=1e-8), name


TRIPLE = "triple-pendulum"


@pytest.mark.slow  # ~60 s cold: compiles the forward-mode Rodas5P training step of the triple pendulum
def test_adaptive_training_gradient_matches_central_differences_without_recompiling(caplog):
    """The triple pendulum's tolerances go to the adaptive kernel with Rodas5P (stiff), forward mode
    for 4 gains; dL/dθ == central differences (h = 1e-3 in θ; tight tolerances keep the step-sequence
    jumps of the adaptive map, O(rtol), below the FD truncation), and new gain values reuse the program."""
    import logging

    ex = get_example(TRIPLE)
    tuned = ("b", "k", "eps", "eta")
    gains = dict(ex.gains["matrix-smc"])
    param = GainParametrisation("matrix-smc", tuned, {k: v for k, v in gains.items() if k not in tuned})
    theta0 = param.theta({k: gains[k] for k in tuned})
    _, plan = training_plan(ex, param.controller(theta0), t1=0.02, rtol=1e-9, atol=1e-12, inputs=4)
    assert (plan.engine, plan.method, plan.gradients) == ("adaptive", "rodas5p", "forward")
    assert "stiff" in plan.reason and "forward mode" in plan.reason
    draws = sample_draws(TRIPLE, 2, 0)
    spec = LossSpec(weights={"ise": 1.0}, effort_limit=None)
    scales = reference_scales(TRIPLE, "matrix-smc", gains, draws, plan.forward)
    loss = make_batch_loss(TRIPLE, param, spec, scales, sim_kwargs=plan.gradient)
    vg = jax.jit(plan.value_and_grad(loss, has_aux=True))
    (value, _), grad = vg(theta0, draws)
    # normalised by the same engine's forward program: the forward-mode program's primal agrees with it to
    # round-off amplified by the stiff loop (the two fuse differently; measured 2.1e-9 at c2c76c9, 6.8e-9 since
    # the parts-wise Jacobian and the nominal motion held out of the derivative)
    assert float(value) == pytest.approx(1.0, rel=1e-7)
    f = jax.jit(lambda th: loss(th, draws)[0])
    h = 1e-3
    scale = max(abs(float(v)) for v in grad.values())
    for name in tuned:
        fd = (float(f({**theta0, name: theta0[name] + h})) - float(f({**theta0, name: theta0[name] - h}))) / (2 * h)
        # measured: b, eps, eta within 1e-4 relative; dL/dθ_k (30x smaller than the rest) 3.6e-3 relative
        assert float(grad[name]) == pytest.approx(fd, rel=1e-3, abs=1e-3 * scale), name
    assert abs(float(grad["b"])) > 1e-2 and abs(float(grad["eps"])) > 1e-2  # not vacuous
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            (v2, _), _ = vg({k: v + 0.05 for k, v in theta0.items()}, draws)
    finally:
        jax.config.update("jax_log_compiles", False)
    assert not [r for r in caplog.records if "ompil" in r.getMessage()], [r.getMessage() for r in caplog.records]
    assert float(v2) != float(value)


def test_one_engine_choice_for_tuning_and_the_worst_case_search():
    """plan_gradients: fixed step -> the fixed-step kernel (reverse, vmapped loop, checkpoints as a block
    length); tolerances -> the adaptive kernel with the guard's method, forward mode for few inputs;
    'diffrax' -> RecursiveCheckpointAdjoint; impossible requests are refused naming the option."""
    ex = get_example(TRIPLE)
    ctrl = make_controller("matrix-smc", ex.gains["matrix-smc"])
    p = plan_gradients(dict(t1=0.2, dt=1e-4), checkpoints=10)
    assert (p.engine, p.gradients) == ("fixed-step", "reverse")
    assert p.gradient.lower_linalg is False and p.gradient.checkpoint_every == 200
    assert p.forward.lower_linalg is None  # forward runs keep the scalarised loop
    kw = dict(t1=1.0, dt=None, rtol=1e-7, atol=1e-10)
    few = plan_gradients(kw, ex.problem(), ctrl, inputs=FORWARD_MODE_MAX_INPUTS)
    many = plan_gradients(kw, ex.problem(), ctrl, inputs=FORWARD_MODE_MAX_INPUTS + 1, checkpoints=50)
    assert (few.method, few.gradients, many.gradients) == ("rodas5p", "forward", "reverse")
    assert many.gradient.checkpoints == 50 and few.forward.method == "rodas5p"
    assert plan_gradients(kw, inputs=2).method == "dopri5"  # no problem to run the guard on: the pair
    assert plan_gradients(kw, engine="ros3p").method == "ros3p"
    d = plan_gradients(kw, engine="diffrax", checkpoints=7)
    assert d.engine == "diffrax" and d.to_dict()["options"]["adjoint"].endswith("checkpoints=7)")
    json.dumps(few.to_dict())
    with pytest.raises(ConfigError, match="method must be one of"):
        plan_gradients(kw, engine="rk45")
    with pytest.raises(ConfigError, match="gradients='forward'"):
        plan_gradients(dict(t1=0.2, dt=1e-4), gradients="forward")
    with pytest.raises(ConfigError, match="checkpoints"):
        plan_gradients(kw, checkpoints=0)


class _FakeObjective:
    """J(z) = Σ_j z_j: the corner (1, ..., 1) is the worst (for the corner-seeding test)."""

    def evaluate(self, z, controller, lanes):
        z = np.asarray(z)
        return z.sum(axis=1), np.zeros(len(z), bool), lanes * -(-len(z) // lanes)


def test_inner_search_is_seeded_with_the_worst_corner():
    """Each outer step simulates the 2^d corners with the current points; the weakest point is
    restarted at the worst corner when that corner is worse, and not twice."""
    ex = get_example(SYSTEM)
    param = GainParametrisation("diag-smc", ("b",), {k: v for k, v in ex.gains["diag-smc"].items() if k != "b"})
    adv = WorstCaseAdversary.warm_started(ex, param, dict(SIM), 0, 2, steps=1, scale=1.0)
    assert adv.corners.shape == (8, 3)
    adv.objective = _FakeObjective()
    z_before = adv.z.copy()
    rec = adv._seed_with_corner(None)
    weakest = int(np.argmin(z_before.sum(axis=1)))
    assert rec["replaced_start"] == weakest and rec["worst_corner"] == [1.0, 1.0, 1.0]
    np.testing.assert_array_equal(adv.z[weakest], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(adv.z[1 - weakest], z_before[1 - weakest])
    assert adv._seed_with_corner(None)["replaced_start"] is None  # already a current point
    off = WorstCaseAdversary.warm_started(ex, param, dict(SIM), 0, 2, steps=1, scale=1.0, corners=False)
    assert off._seed_with_corner(None) is None


@pytest.mark.parametrize("name", ["diag-smc", "matrix-smc", "pid", "boundary-layer-smc"])
def test_extreme_parameters_still_give_valid_controllers(name):
    """Any finite θ maps to gains the controllers accept; the s-gain cap holds by construction."""
    ex = get_example(SYSTEM)
    tuned_names = {
        "diag-smc": ("b", "k", "eps", "eta", "gamma", "mu_min", "mu_max"),
        "matrix-smc": ("b", "k", "eps", "eta", "gamma", "lambda_max"),
        "pid": ("kp", "ki", "kd"),
        "boundary-layer-smc": ("b", "k", "eps", "mu_min", "mu_max", "gamma"),
    }[name]
    fixed = {k: v for k, v in ex.gains[name].items() if k not in tuned_names}
    cap = CAP if name in ("diag-smc", "matrix-smc") else None
    param = GainParametrisation(name, tuned_names, fixed, cap)
    rng = np.random.default_rng(0)
    thetas = [{k: jnp.asarray(v) for k, v in zip(tuned_names, row, strict=True)}
              for row in [*rng.normal(0, 15, (20, len(tuned_names))),
                          np.full(len(tuned_names), 30.0), np.full(len(tuned_names), -30.0)]]
    for th in thetas:
        g = {k: float(v) for k, v in param.gains(th).items()}
        make_controller(name, g)  # raises ValueError on an invalid gain
        if "mu_max" in g:
            assert g["mu_min"] < g["mu_max"]
        if cap is not None:
            assert s_gain(name, g) <= cap * (1 + 1e-12)
    # round trip from the paper's gains
    init = {k: ex.gains[name].get(k, 1e-3) for k in tuned_names}
    th = param.theta(init)
    back = param.gains(th)
    for k in tuned_names:
        want = max(init[k], 1e-3) if k == "eta" else init[k]
        assert float(back[k]) == pytest.approx(want, rel=1e-10)


def test_cap_rejects_initial_gains_above_it():
    param = GainParametrisation("diag-smc", ("b", "k", "eps", "eta"),
                                {"gamma": 2.0, "mu_min": 0.1, "mu_max": 0.3}, 1e4)
    with pytest.raises(ValueError, match="max_s_gain"):
        param.theta({"b": 10.0, "k": 5.0, "eps": 1e-3, "eta": 0.0})  # c = 2e4 > 1e4


def test_cvar_and_loss_spec():
    x = jnp.array([1.0, 5.0, 2.0, 4.0])
    assert float(reduce_draws(x, "mean", 0.5)) == pytest.approx(3.0)
    assert float(reduce_draws(x, "cvar", 0.5)) == pytest.approx(4.5)  # mean of the worst 2
    assert float(reduce_draws(x, "cvar", 0.9)) == pytest.approx(5.0)
    terms = {"ise": x, "max_error": x, "effort": 2 * x, "chattering": x}
    scales = {"ise": 3.0, "max_error": 1.0, "effort": 6.0, "chattering": 1.0}
    val, aux = combine_loss(terms, scales, LossSpec(weights={"ise": 1.0}, effort_limit=0.5,
                                                    effort_penalty=10.0))
    assert float(aux["effort_ratio"]) == pytest.approx(1.0)
    assert float(val) == pytest.approx(1.0 + 10.0 * 0.5**2)
    with pytest.raises(ValueError, match="unknown term"):
        LossSpec(weights={"iae": 1.0})
    with pytest.raises(ValueError, match="alpha"):
        LossSpec(reduce="cvar", alpha=1.0)


def test_draws_stay_in_the_box_and_depend_on_the_seed():
    a = sample_draws(SYSTEM, 200, 0)
    b = sample_draws(SYSTEM, 200, 1)
    assert np.all(np.abs(np.asarray(a["m"]) / 5.0 - 1) <= 0.2)
    assert np.all(np.abs(np.asarray(a["g"]) / 9.0 - 1) <= 0.1)
    assert np.all(np.abs(np.asarray(a["cd"]) / 0.6 - 1) <= 0.25)
    assert not np.allclose(a["m"], b["m"])
    assert np.ptp(np.asarray(a["m"])) > 1.5  # spans most of [4, 6]
    t = sample_draws("triple-pendulum", 50, 0)
    assert set(t) == {"m1", "m2", "m3", "g"}
    assert np.all(np.abs(np.asarray(t["g"]) / 9.81 - 1) <= 0.05)


def test_sign_smc_gradient_is_only_pathwise():
    """Non-smooth case, shown honestly: with sgn(s) (Eq. (30)) the loss is a staircase in Γ at the
    scale of the switching pattern, so central differences do not settle as h shrinks, and the AD
    (pathwise, branch-frozen) gradient is not the slope of the secant.  The same check on the
    continuous diag-smc (above) agrees to 2e-4."""
    param = GainParametrisation("sign-smc", ("gamma",),
                                {"b": 10.0, "k": 5.0, "mu_min": 0.1, "mu_max": 0.3}, None)
    draws = sample_draws(SYSTEM, 1, 0)
    spec = LossSpec(weights={"ise": 1.0}, effort_limit=None)
    scales = {k: 1.0 for k in ("ise", "max_error", "effort", "chattering")}
    loss = make_batch_loss(SYSTEM, param, spec, scales, sim_kwargs=dict(t1=0.05, dt=2e-4))
    th0 = param.theta({"gamma": 2.0})
    f = jax.jit(lambda th: loss(th, draws)[0])
    ad = float(jax.jit(jax.grad(lambda th: loss(th, draws)[0]))(th0)["gamma"])
    fds = []
    for h in (1e-2, 1e-3, 1e-4, 1e-5):
        fp = float(f({"gamma": th0["gamma"] + h}))
        fm = float(f({"gamma": th0["gamma"] - h}))
        fds.append((fp - fm) / (2 * h))
    assert all(math.isfinite(v) for v in [ad, *fds])
    spread = (max(fds) - min(fds)) / abs(np.median(fds))
    assert spread > 0.05, (ad, fds)


@pytest.mark.slow  # ~1-3 min: compiles the training step and the held-out (saved-trajectory) batch
def test_cli_tune_writes_reusable_gains(tmp_path, capsys):
    """``smcjax tune`` end to end at toy size: tuning.json with the loss curve, held-out before/after
    on another seed, and a ``smcjax run`` command that the run parser accepts as is."""
    out = tmp_path / "tune"
    argv = ["tune", SYSTEM, "--draws", "2", "--steps", "2", "--lr", "0.2", "--seed", "3",
            "--t1", str(SIM["t1"]), "--dt", str(SIM["dt"]), "--loss", "ise", "--loss", "effort=0.1",
            "--gain", "eta=2000", "--heldout-draws", "2", "--heldout-t1", "0.05", "--out", str(out)]
    assert cli.main(argv) == 0
    rep = json.loads((out / "tuning.json").read_text())
    assert {"gains", "initial_gains", "loss_curve", "heldout", "training", "run_command"} <= set(rep)
    assert rep["heldout"]["seed"] != rep["training"]["seed"]
    assert len(rep["loss_curve"]) == 3  # the start and two Adam steps
    for label in ("initial", "tuned"):
        assert rep["heldout"][label]["diverged_draws"] == 0
        assert math.isfinite(rep["heldout"][label]["metrics"]["loss"])
    assert (out / "loss_curve.png").stat().st_size > 1000
    words = shlex.split(rep["run_command"])
    assert words[:2] == ["smcjax", "run"]
    args = cli.build_parser().parse_args(words[1:])
    gains = cli.parse_key_values(args.gain, "--gain")
    assert gains == pytest.approx(rep["gains"])
    make_controller(args.controller, gains)  # valid gains
    with pytest.raises(SystemExit):
        cli.main(["tune", SYSTEM, "--loss", "iae", "--out", str(out)])
    assert "unknown term" in capsys.readouterr().err


def test_heldout_settings_are_the_paper_setup_unless_overridden():
    """One resolver (SolverSettings.resolve): the example's stepping only when no stepping option is
    given, so a user's dt never inherits the example's tolerances and a 0 is never replaced."""
    sph, tri = get_example("spherical-pendulum"), get_example("triple-pendulum")
    s = heldout_settings(sph)
    assert (s.t1, s.dt, s.adaptive, s.solver) == (10.0, 1e-4, False, "dopri5")
    s = heldout_settings(tri, t1=2.0)
    assert (s.t1, s.dt, s.rtol, s.atol) == (2.0, None, 1e-8, 1e-12)
    s = heldout_settings(tri, dt=1e-5)
    assert (s.dt, s.adaptive) == (1e-5, False)
    assert heldout_settings(sph, rtol=1e-6, atol=1e-9).simulate_kwargs()["rtol"] == 1e-6
    for kwargs, option in ((dict(rtol=0.0, atol=1e-12), "rtol"), (dict(rtol=1e-6), "atol"),
                           (dict(t1=0.0), "t1"), (dict(dt=-1e-4), "dt"), (dict(solver="rk4"), "solver")):
        with pytest.raises(ConfigError, match=option):
            heldout_settings(tri, **kwargs)


@pytest.mark.parametrize("kwargs, option", [(dict(dt=0.0), "dt"), (dict(t1=-1.0), "t1"),
                                            (dict(rtol=1e-6), "atol"), (dict(solver="rk4"), "solver"),
                                            (dict(lr=0.0), "lr")])
def test_tune_refuses_a_bad_training_setup_before_compiling(monkeypatch, kwargs, option):
    _no_simulation(monkeypatch)
    with pytest.raises(ConfigError, match=option):
        tune(SYSTEM, "diag-smc", draws=1, steps=1, **kwargs)


def _must_not_run(*args, **kwargs):
    raise AssertionError("the bad option must be refused before any simulation")


def _no_simulation(monkeypatch):
    """tune's first simulations: the reference run (robust tuning) and the compiled training step."""
    monkeypatch.setattr("smcjax.studies.tune.training.reference_scales", _must_not_run)
    monkeypatch.setattr("smcjax.studies.tune.training._compile", _must_not_run)


@pytest.mark.parametrize("heldout_sim, option", [(dict(t1=0.0), "t1"), (dict(rtol=1e-6), "atol")])
def test_heldout_setup_is_checked_before_training(tmp_path, monkeypatch, heldout_sim, option):
    monkeypatch.setattr("smcjax.studies.tune.evaluation.tune", _must_not_run)
    with pytest.raises(ConfigError, match=option):
        tune_and_evaluate(SYSTEM, out=str(tmp_path / "t"), heldout_sim=heldout_sim, log=lambda *a: None)


def test_before_compile_gets_the_start_gains_after_the_option_checks(monkeypatch):
    """tune calls before_compile (where tune_and_evaluate starts the overlapped held-out run) with its start
    gains (eta = 0 moved to 1e-3) just before compiling, and not at all when an option is refused."""
    seen = []

    def stop(*a, **k):
        raise _Compiling

    monkeypatch.setattr("smcjax.studies.tune.training._compile", stop)
    with pytest.raises(_Compiling):
        tune(SYSTEM, "diag-smc", draws=2, steps=1, initial_gains={"eta": 0.0}, max_s_gain=CAP,
             before_compile=seen.append, **SIM)
    assert len(seen) == 1 and seen[0]["eta"] == pytest.approx(1e-3) and seen[0]["b"] == 10.0
    with pytest.raises(ConfigError, match="steps"):
        tune(SYSTEM, "diag-smc", draws=2, steps=-1, before_compile=seen.append, **SIM)
    assert len(seen) == 1


class _Compiling(Exception):
    pass


def test_overlapped_heldout_run_gives_the_sequential_report(tmp_path, monkeypatch):
    """The initial gains' held-out run in a second thread (overlap, the default) while training compiles:
    the same numbers as one after the other, and that run starts from tune's start gains (eta moved)."""
    from smcjax.studies.tune import evaluation

    real, threads = evaluation._heldout_run, []

    def recorded(ex, name, gains, *args):
        threads.append((threading.current_thread().name, dict(gains)))
        return real(ex, name, gains, *args)

    monkeypatch.setattr(evaluation, "_heldout_run", recorded)
    kw = dict(draws=2, heldout_draws=2, steps=1, lr=0.2, t1=0.01, dt=2e-4, heldout_sim={"t1": 0.01},
              initial_gains={"eta": 0.0}, max_s_gain=CAP, log=lambda *a: None)
    reps = {o: tune_and_evaluate(SYSTEM, out=str(tmp_path / str(o)), overlap=o, **kw) for o in (True, False)}
    assert [t[0].startswith("smcjax-heldout") for t in threads] == [True, False, False, False]
    assert threads[0][1]["eta"] == pytest.approx(1e-3) == reps[True]["heldout"]["initial"]["gains"]["eta"]
    for label in ("initial", "tuned"):
        a, b = (reps[o]["heldout"][label] for o in (True, False))
        assert a["gains"] == b["gains"] and a["metrics"] == b["metrics"]
    assert reps[True]["loss_curve"] == reps[False]["loss_curve"]


@pytest.mark.parametrize("extra, message", [
    (["--dt", "0"], "--dt must be finite and > 0"),
    (["--t1", "-1"], "--t1 must be finite and > 0"),
    (["--rtol", "1e-6"], "atol"),
    (["--method", "rk45"], "--method"),
    (["--checkpoints", "0"], "checkpoints"),
    (["--robust", "worst-case", "--inner-corners", "all"], "--inner-corners"),
    (["--actual", "m=5"], "--actual is not used"),
    (["--solver", "rk4"], "unknown solver"),
    (["--heldout-t1", "0"], "--heldout-t1"),
    (["--max-s-gain", "big"], "--max-s-gain"),
    (["--effort-limit", "x"], "--effort-limit"),
    (["--robust", "average"], "--robust"),
    (["--robust", "worst-case", "--inner-steps", "0"], "--inner-steps"),
    (["--robust", "worst-case", "--inner-starts", "two"], "--inner-starts"),
])
def test_cli_tune_refuses_bad_options_up_front(tmp_path, monkeypatch, capsys, extra, message):
    """Exit status 2 with the option named, before any training (nothing replaced by a default)."""
    monkeypatch.setattr("smcjax.cli.tune.tune_and_evaluate", _must_not_run)
    with pytest.raises(SystemExit) as exc:
        cli.main(["tune", SYSTEM, "--out", str(tmp_path / "t"), *extra])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("kwargs, option", [(dict(robust="average"), "robust"),
                                            (dict(robust="worst-case", inner_steps=0), "inner_steps"),
                                            (dict(robust="worst-case", inner_starts=1.5), "inner_starts")])
def test_tune_refuses_bad_robust_options_before_simulating(monkeypatch, kwargs, option):
    _no_simulation(monkeypatch)
    with pytest.raises(ConfigError, match=option):
        tune(SYSTEM, "diag-smc", draws=1, steps=1, t1=0.05, **kwargs)


@pytest.mark.slow  # ~3-5 min on 2 shared cores: compiles the training step, the inner ascent and the fresh search
def test_cli_robust_worst_case_tuning(tmp_path, capsys):
    """``smcjax tune --robust worst-case`` at toy size: every outer step runs the inner search, the
    adversarial points stay in the draws' box, and tuning.json has the robust record and a fresh
    worst-case search for the initial and the tuned gains (old keys kept)."""
    out = tmp_path / "robust"
    argv = ["tune", SYSTEM, "--draws", "2", "--steps", "2", "--lr", "0.2", "--seed", "3",
            "--t1", "0.05", "--dt", "2e-4", "--loss", "max_error", "--heldout-draws", "2",
            "--heldout-t1", "0.05", "--robust", "worst-case", "--inner-steps", "2", "--inner-starts", "2",
            "--out", str(out)]
    assert cli.main(argv) == 0
    rep = json.loads((out / "tuning.json").read_text())
    assert {"gains", "initial_gains", "loss_curve", "heldout", "training", "run_command", "robust"} <= set(rep)
    rob = rep["robust"]
    assert (rob["mode"], rob["inner_steps"], rob["inner_starts"]) == ("worst-case", 2, 2)
    assert len(rob["steps"]) == len(rep["loss_curve"]) == 3
    box = rob["box"]
    for st in rob["steps"]:
        z = np.asarray(st["z"])
        assert z.shape == (2, len(box["searched"])) and np.all(np.abs(z) <= 1.0)
        assert st["gradient_evaluations"] >= 1
        assert all(v is not None and v > 0 for v in st["values"])
    # the adversarial points' parameters (p = mid + half z) are what the outer loss was evaluated on
    assert set(box["searched"]) == {"m", "g", "cd"}
    wc = rep["heldout"]["worst_case"]
    assert wc["settings"]["seed"] == rep["heldout"]["seed"]
    for label in ("initial", "tuned"):
        assert math.isfinite(wc[label]["value"]) and not wc[label]["diverged"]
        assert all(box["lo"][k] - 1e-9 <= v <= box["hi"][k] + 1e-9 for k, v in wc[label]["params"].items())
    assert "fresh worst case" in capsys.readouterr().out


def test_a_bare_adaptive_setup_trains_on_the_engine_tune_picks():
    """make_batch_loss/reference_scales with bare tolerances (no method) ask choose_method on the system's
    loop, as tune does: the triple pendulum's paper gains are stiff, so Rodas5P (the explicit pair needed
    ~300x the attempts at its stability edge); a fixed step keeps the fixed-step kernel."""
    from smcjax.studies.tune.training import _engine, _given_controller

    ex = get_example(TRIPLE)
    param = GainParametrisation("matrix-smc", ("b", "k"), {k: v for k, v in ex.gains["matrix-smc"].items()
                                                           if k not in ("b", "k")})
    ctrl = _given_controller(ex, param)
    bare = dict(t1=0.1, rtol=1e-7, atol=1e-10)
    assert _engine(bare, "gradient", ex, ctrl).method == "rodas5p"
    assert _engine(bare, "forward", ex, ctrl).method == "rodas5p"
    assert _engine(bare, "gradient").method == "dopri5"  # no system given: the solver's pair
    assert _engine(dict(t1=0.1, dt=1e-4), "gradient", ex, ctrl).kind == "fixed-step"
    assert _given_controller(ex, GainParametrisation("pid", ("kp",), {})) is not None
    bare_ex = dataclasses.replace(ex, gains={})  # a system that gives no gains: the solver's pair
    assert _given_controller(bare_ex, GainParametrisation("diag-smc", ("b",), {})) is None
