"""Worst-case search (smcjax.studies.worst_case_search, ``smcjax worst-case``) on a tiny problem.

One set-up is shared (its compiled programs too): the spherical pendulum with the paper's
diagonal SMC over 0.05 s (500 steps of h = 1e-4), the default box (m ±20 %, g ±10 %, C_D ±25 %),
4 starts from an 8-draw sweep, 4 ascent steps, the 8 corners and the reference re-simulation.
"""

import json
import os
from contextlib import nullcontext

import jax.numpy as jnp
import numpy as np
import pytest

from smcjax import cli
from smcjax.closedloop.metrics import Metrics
from smcjax.studies import worst_case
from smcjax.studies.worst_case_search import (
    GRADIENT_COST,
    WORST_CASE_METRICS,
    ParameterBox,
    forward_program,
    make_worst_case_setup,
    metric_value,
    objective_for,
    plan_search,
)

SYSTEM = "spherical-pendulum"
SETUP = dict(metric="max_abs_error", t1=0.05, starts=4, sweep_draws=8, steps=4, seed=3, traj_points=51)
JSON_KEYS = ("format", "system", "controller", "gains", "metric", "uncertainty", "bounds", "box", "settings",
             "search", "worst", "ascent_best", "sweep", "corners", "gamma", "diverged_points", "reference",
             "starts", "stopped_early", "simulations", "timing", "worst_trajectory")


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return worst_case(SYSTEM, out=str(tmp_path_factory.mktemp("wc")), **SETUP)


def test_ascent_increases_the_metric(result):
    v = result.path.values  # (T+1, K)
    assert v.shape == (SETUP["steps"] + 1, SETUP["starts"]) and np.all(np.isfinite(v))
    best = v.max(axis=0)
    assert np.all(best >= v[0]) and np.all(best > v[0] * (1 + 1e-3))  # every start climbed
    r = result.report
    assert r["worst"]["value"] >= r["sweep"]["worst"]["value"]
    assert r["ascent_best"]["value"] > r["sweep"]["worst"]["value"]  # the ascent beats its seeds


def test_every_iterate_stays_in_the_box(result):
    z = result.path.z
    assert np.all(np.abs(z) <= 1.0)
    bounds = result.report["bounds"]
    for s in result.report["starts"]:
        for p in s["path"]:
            for k, (lo, hi) in bounds.items():
                assert lo - 1e-12 <= p["params"][k] <= hi + 1e-12, (k, p)
    assert np.any(np.abs(z) == 1.0)  # the projection was active (the worst case leans on the bounds)


def test_gradient_matches_central_differences(result):
    """∂J/∂z of the compiled value_and_grad == central differences of the forward runs (same batch size)."""
    s = make_worst_case_setup(SYSTEM, **{k: v for k, v in SETUP.items() if k not in ("traj_points",)})
    obj = objective_for(s.example, s.box, s.metric, s.engine)
    ctrl = s.controller()
    z0 = result.path.z[0]  # the starts: interior points
    assert np.all(np.abs(z0) < 0.999)
    v, g, div = obj.value_and_grad(z0, ctrl, 1e-6)
    assert not div.any()
    h = 1e-3  # e = q_c − q carries ~1e-15 m of round-off (a difference of O(1) positions): h ≫ 1e-15/|∂J|
    d = s.box.d
    plus = np.repeat(z0, d, axis=0) + h * np.tile(np.eye(d), (z0.shape[0], 1))
    minus = np.repeat(z0, d, axis=0) - h * np.tile(np.eye(d), (z0.shape[0], 1))
    fp, _, _ = obj.evaluate(plus, ctrl, s.plan.starts)
    fm, _, _ = obj.evaluate(minus, ctrl, s.plan.starts)
    fd = ((fp - fm) / (2 * h)).reshape(z0.shape)
    # atol: the central difference's own noise floor, ~1e-15 m round-off in J over 2h ≈ 5e-13 — it matters only
    # for ∂J/∂C_D (≈ 2e-9: drag barely moves the error), the other components (~1e-6) are held to rtol
    np.testing.assert_allclose(g, fd, rtol=2e-4, atol=2e-12)
    np.testing.assert_allclose(v, result.path.values[0], rtol=1e-12)


def test_report_is_complete_and_consistent(result):
    with open(os.path.join(result.out, "worst_case.json")) as f:
        r = json.load(f)
    for key in JSON_KEYS:
        assert key in r, key
    assert r["timing"]["forward_program"] == "forward"  # the fixed-step kernel: a forward program of its own
    sims = r["simulations"]
    assert sims["total"] == sims["sweep"] + sims["ascent"] + sims["final_iterates"] + sims["corners"]
    assert sims["ascent"] == GRADIENT_COST * sims["ascent_gradient_evaluations"]
    assert sims["sweep"] == 8 and sims["corners"] == 8 and sims["total"] <= sims["planned"]
    assert len(r["starts"]) == 4 and {s["origin"] for s in r["starts"]} == {"sweep", "random"}
    assert r["corners"]["count"] == 8 and r["worst"]["value"] >= r["corners"]["worst_value"]
    assert r["worst"]["location"] in ("corner", "face", "interior")
    assert r["worst"]["location"] == "corner" or not r["corners"]["worst_is_on_a_corner"]
    assert r["engine"]["engine"] == "fixed-step" and r["engine"]["gradients"] == "reverse"  # a fixed-step set-up
    ref = r["reference"]
    assert ref["status"] == "successful" and ref["settings"]["dt"] == pytest.approx(2.5e-5)
    assert abs(ref["relative_difference"]) < 1e-3  # a 4x finer step agrees on the worst point
    e = np.asarray(r["worst_trajectory"]["e"])
    assert e.shape == (51, 3) and np.max(np.abs(e)) <= 1.01 * ref["value"]
    assert r["gamma"]["gamma"] == 2.0 and r["metric"]["name"] == "max_abs_error"


def test_metric_definitions():
    z = [[0.0] * 3]
    m = Metrics(**{k: jnp.asarray(v) for k, v in dict(
        max_abs_error=[[1.0, -3.0, 2.0]], max_abs_error_rate=z, control_cost=[[1.0, 2.0, 4.0]],
        max_abs_control=[[5.0, 1.0, 2.0]], total_variation=z, integral_squared_error=z, final_abs_error=z,
        max_uncertainty_inf_norm=[7.0], final_constraint_residual=[[0.0]], adapted_gain_max=[0.0],
        adapted_gain_final=[0.0]).items()})
    got = {k: float(metric_value(m, k)[0]) for k in WORST_CASE_METRICS}
    assert got == {"max_abs_error": 2.0, "control_cost": 7.0, "max_abs_control": 5.0, "max_uncertainty_inf_norm": 7.0}


def test_box_coordinates_round_trip():
    from smcjax.studies.uncertainty import UncertaintySet

    u = UncertaintySet(("m", "g", "cd"), {"m": 5.0, "g": 9.0, "cd": 0.6}, {"m": 0.2, "cd": 0.25})
    box = ParameterBox.from_uncertainty(u)
    assert box.drawn == ("m", "cd") and box.corners().shape == (4, 2)
    p = box.params_np(np.array([[-1.0, 1.0], [0.0, 0.0]]))
    np.testing.assert_allclose(p["m"], [4.0, 5.0])
    np.testing.assert_allclose(p["cd"], [0.75, 0.6])
    np.testing.assert_allclose(p["g"], [9.0, 9.0])
    np.testing.assert_allclose(box.z_of(p), [[-1.0, 1.0], [0.0, 0.0]])
    assert box.location([1.0, -1.0])[0] == "corner" and box.location([0.2, 1.0]) == ("face", {"m": None, "cd": "hi"})


def test_budget_cuts_the_steps_and_refuses_too_small_budgets():
    plan = plan_search(3, starts=8, sweep_draws=64, sweep_starts=None, steps=50, corners="auto", budget=1000)
    assert plan.fixed_cost() == 64 + 8 + 8 and plan.sweep_starts == 4
    assert plan.steps == (1000 - 80) // (GRADIENT_COST * 8) and plan.planned() <= 1000
    with pytest.raises(ValueError, match="--budget 100: too small"):
        plan_search(3, starts=8, sweep_draws=64, sweep_starts=None, steps=5, corners="auto", budget=100)
    wide = plan_search(7, starts=8, sweep_draws=8, sweep_starts=0, steps=1, corners="auto", budget=None)
    assert wide.corners is False and wide.n_corners == 128


def test_the_default_sizes_reach_the_setup_and_fit_its_budget():
    """worst_case()'s sizes left out (None): the defaults, or fitted to --budget (no simulation runs here)."""
    plain = make_worst_case_setup(SYSTEM, metric="max_abs_error", t1=0.05, dt=1e-4)
    assert (plain.plan.starts, plain.plan.sweep_draws) == (8, 64)
    tight = make_worst_case_setup(SYSTEM, metric="max_abs_error", t1=0.05, dt=1e-4, budget=40)
    assert tight.plan.planned() <= 40 and tight.plan.steps >= 1 and tight.plan.starts < 8


@pytest.mark.parametrize("d, budget", [(8, 40), (3, 40), (8, 100), (2, 31), (8, 151), (8, 152), (8, 10_000)])
def test_a_budget_shrinks_the_default_sizes_until_one_step_fits(d, budget):
    """Sizes left at their defaults (None) shrink to a budget that cannot hold them (fewer starts first, then a
    smaller sweep); the plan then fits and takes at least one step; given sizes never change (refused instead)."""
    plan = plan_search(d, starts=None, sweep_draws=None, sweep_starts=None, steps=10, corners="auto", budget=budget)
    assert plan.planned() <= budget and plan.steps >= 1
    assert 1 <= plan.starts <= 8 and plan.starts <= plan.sweep_draws <= 64
    assert plan.sweep_draws % plan.starts == 0 or plan.sweep_draws == 64
    corner_lanes = 0 if 2 ** d > 64 else -(-2 ** d // 8) * 8  # "auto" corners, in lanes of 8 starts
    if 64 + corner_lanes + 8 + GRADIENT_COST * 8 <= budget:  # the defaults fit: unchanged
        assert (plan.starts, plan.sweep_draws) == (8, 64)
    default = plan_search(d, starts=None, sweep_draws=None, sweep_starts=None, steps=10, corners="auto", budget=None)
    assert (default.starts, default.sweep_draws) == (8, 64)
    with pytest.raises(ValueError, match=f"--budget {budget}: too small") if budget < 152 else nullcontext():
        plan_search(d, starts=8, sweep_draws=64, sweep_starts=None, steps=10, corners=False, budget=budget)
    kept = plan_search(d, starts=None, sweep_draws=2, sweep_starts=None, steps=10, corners=False, budget=budget)
    assert kept.sweep_draws == 2  # a given sweep size stays; only the starts shrink
    with pytest.raises(ValueError, match="--budget 5: too small"):  # not even one start and one step
        plan_search(d, starts=None, sweep_draws=None, sweep_starts=None, steps=10, corners="auto", budget=5)


def test_cli_bad_metric_exits_2_naming_the_metrics(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["worst-case", SYSTEM, "--metric", "max_error"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--metric" in err and all(m in err for m in WORST_CASE_METRICS)


def test_cli_writes_json_and_figure(result, tmp_path, capsys):
    out = str(tmp_path / "cli")
    rc = cli.main(["worst-case", SYSTEM, "--metric", "max_abs_error", "--t1", "0.05", "--starts", "4",
                   "--draws", "8", "--steps", "4", "--seed", "3", "--traj-points", "51", "--out", out])
    assert rc == 0
    with open(os.path.join(out, "worst_case.json")) as f:
        r = json.load(f)
    assert r["worst"]["value"] == pytest.approx(result.report["worst"]["value"], rel=1e-12)
    assert os.path.getsize(os.path.join(out, "worst_case.png")) > 1000
    printed = capsys.readouterr().out
    assert "worst max_abs_error" in printed and "reference re-simulation" in printed


def test_new_gains_do_not_recompile(result, caplog):
    """The controller is a traced argument: an outer loop over gains (robust tuning) reuses the programs."""
    import logging

    import jax

    s = make_worst_case_setup(SYSTEM, **{k: v for k, v in SETUP.items() if k not in ("traj_points",)})
    obj = objective_for(s.example, s.box, s.metric, s.engine)
    z = result.path.z[-1]
    base = s.controller()
    stronger = type(base)(**{**{k: getattr(base, k) for k in s.gains}, "gamma": jnp.asarray(4.0)})
    obj.forward(z, base)
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level(logging.WARNING):
            v_strong, _ = obj.forward(z, stronger)
            obj.value_and_grad(z, stronger, 1e-6)
    finally:
        jax.config.update("jax_log_compiles", False)
    assert not [r for r in caplog.records if "ompil" in r.getMessage()], [r.getMessage() for r in caplog.records]
    v_base, _ = obj.forward(z, base)
    assert np.all(v_strong < v_base)  # a larger Γ gives smaller errors (Fig. 15)


@pytest.mark.slow  # ~45 s cold: compiles the forward-mode Rodas5P objective of the triple pendulum
def test_adaptive_setup_searches_on_the_adaptive_kernel_in_forward_mode():
    """Tolerances: the search runs on the adaptive kernel with the method the step-stability guard picks
    (Rodas5P for the paper gains, as ``smcjax sweep``); ∂J/∂z of the d = 3 inputs is taken in forward mode
    (3 tangents, each moving one coordinate of every point: the points are independent lanes) and
    equals central differences of the forward runs."""
    s = make_worst_case_setup(SYSTEM, metric="control_cost", t1=0.02, rtol=1e-9, atol=1e-12, starts=2,
                              sweep_draws=2, steps=1, corners=False, verify=False, seed=3)
    assert (s.engine.kind, s.engine.method) == ("adaptive", "rodas5p")
    obj = objective_for(s.example, s.box, s.metric, s.engine)
    assert (obj.plan.engine, obj.plan.gradients) == ("adaptive", "forward")
    ctrl = s.controller()
    z0 = np.array([[0.3, -0.2, 0.5], [-0.6, 0.4, -0.1]])
    lines = []
    v, g, div = obj.value_and_grad(z0, ctrl, 2.0, lines.append)
    assert lines[0].startswith("compiling the search's gradient program (2 points, adaptive rodas5p, forward mode")
    assert lines[-1].startswith("compiled the search's gradient program") and len(obj._compiled) == 1
    assert not div.any() and g.shape == z0.shape
    v_fwd, _ = obj.forward(z0, ctrl)
    np.testing.assert_allclose(v, v_fwd, rtol=1e-12)
    # two forward batches and an ascent step: the forward runs reuse the compiled gradient program
    assert forward_program(s) == "gradient"
    assert forward_program(make_worst_case_setup(SYSTEM, **{k: v for k, v in SETUP.items() if k != "traj_points"})) \
        == "forward"  # the fixed-step kernel: its forward program is another loop (scalarised)
    v_grad, div_grad = obj.forward(z0, ctrl, program="gradient")
    np.testing.assert_allclose(v_grad, v_fwd, rtol=1e-12)
    assert not div_grad.any()
    h = 1e-3
    d = s.box.d
    plus = np.repeat(z0, d, axis=0) + h * np.tile(np.eye(d), (2, 1))
    minus = np.repeat(z0, d, axis=0) - h * np.tile(np.eye(d), (2, 1))
    fd = ((obj.evaluate(plus, ctrl, 2)[0] - obj.evaluate(minus, ctrl, 2)[0]) / (2 * h)).reshape(z0.shape)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-9 * np.max(np.abs(fd)))
    assert np.all(np.abs(g[:, 0]) > 1e-3 * np.max(np.abs(g)))  # ΔE depends on the mass: not vacuous
