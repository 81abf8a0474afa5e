"""The paper reproduction (``smcjax reproduce --quick``): files, results.json and the claims.

One quick reproduction is run per module (spherical pendulum 3 s, triple pendulum 2 s) and its
``results.json`` is read back from disk.  Tolerances are physical, not fitted:

* sign SMC peak: K_i/m_i = (Γ + (1 − √(μ_m/μ_M))|b ė + k e|)/(μ_m m) = 4 + O(|w|/μ_m m), and
  |w| = |b ė + k e| ≲ 1e-4 after the transient (Eq. (31)), so |peak − 4| ≤ 0.05 is generous.
* Γ = 20 / μ_m = 0.01 error ratios: the continuous law confines |s| to a layer ∝ ε μ_m/Γ
  (Eqs. (32)-(38)), so the errors shrink 10× exactly in the layer-dominated regime; ±10 %.
* triple pendulum: u = −ρ M⁻¹ s (Eq. (47)) with ρ ∝ λ_M Γ, so the errors shrink ≈ ρ ratio
  (16.7×); [10, 25] accepts the ‖B ė + K e‖∞ term of ρ and the η term.
* control cost insensitivity: after the transient u ≈ −(M_a⁻¹M)⁻¹ δq̈ (Eq. (19), ė ≈ 0)
  does not depend on Γ, μ bounds: spread < 1e-3 (the paper's own spread is 9e-5).

The last tests run the same claim checks on a sign-flipped controller and require them to fail.
"""

import json
import os

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.cli import build_parser
from smcjax.closedloop.simulate import simulate
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.plots.paper import paper_figures
from smcjax.studies.reproduce import (
    SPHERICAL_CLAIMS,
    TRIPLE_CLAIMS,
    Settings,
    evaluate_claims,
    reproduce,
    setup_record,
    spherical_claims,
    spherical_runs,
    spherical_specs,
    triple_claims,
    triple_specs,
)
from smcjax.systems import get_example

FIGS = [f"fig{n:02d}.png" for n in (*range(2, 21), *range(22, 30))]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("repro"))
    reproduce(d, Settings.quick(), figures=paper_figures, log=lambda *a: None)
    return d


@pytest.fixture(scope="module")
def results(out):
    with open(os.path.join(out, "results.json")) as f:
        return json.load(f)


def claim(results, cid):
    (c,) = [c for c in results["claims"] if c["id"] == cid]
    return c


def test_every_file_is_written(out):
    for name in FIGS + ["table1.csv", "table1.md", "results.json", "REPORT.md"]:
        path = os.path.join(out, name)
        assert os.path.getsize(path) > 200, name
    with open(os.path.join(out, "table1.csv")) as f:
        rows = f.read().strip().splitlines()
    assert len(rows) == 5 and rows[1].startswith("ΔE_x") and "5.8207" in rows[1]
    report = open(os.path.join(out, "REPORT.md")).read()
    for c in json.load(open(os.path.join(out, "results.json")))["claims"]:
        assert c["id"] in report


def test_results_schema(results):
    assert results["mode"] == "quick"
    assert set(results["figures"]) == set(FIGS)
    for c in results["claims"]:
        assert {"statement", "paper", "measured", "verdict", "reason", "setup"} <= set(c)
        assert c["verdict"] in ("reproduced", "not reproduced")
        assert c["setup"], c["id"]


def test_only_the_stated_stiff_setups_diverge(results):
    """Γ = 20 or μ_m = 0.01 at DP5 dt = 1e-4: h λ = −3.33 is outside DP5's interval (−3.307)."""
    runs = results["runs"]
    for name, r in runs.items():
        assert r["diverged"] == name.endswith("-paperdt"), name
    c = claim(results, "stated_setup_stability_gamma20")
    assert c["measured"]["h_lambda"] < c["measured"]["dp5_real_limit"] < -3.2


def test_gamma_estimate_fig07(results, out):
    c = claim(results, "fig07_gamma_estimate")
    m = c["measured"]
    assert m["axis"] == "z" and m["bound_gamma_holds"]
    assert 1.2 < m["value"] < 1.4


def _numpy_dqdd0():
    """δq̈(0) of Eq. (55) with q_c = q (Eqs. (49), (53), (54), (56)) in plain NumPy."""
    L = 3.0
    q = np.array([L / np.sqrt(2), L / 2, -L / 2])
    v = np.array([-np.sqrt(2), 2.0, 0.0])

    def accel(m, g, cd):
        drag = 0.5 * cd * 0.01 * np.pi / m * 1.2754 * np.linalg.norm(v) * v
        return np.array([0, 0, -g]) + (g * q[2] - v @ v) / (q @ q) * q - drag

    m, a = 5.0, accel(5.0, 9.0, 0.6)
    b1 = -2 * v[0] ** 2 - 2 * v[1] ** 2 - 6 * (2 * q[0] * v[0] + 2 * q[1] * v[1]) - 5 * (
        q[0] ** 2 + q[1] ** 2 - L**2 / 4)
    b2 = -6 * v[2] - 5 * (q[2] + np.sqrt(3) / 2 * L)
    r = q[0] ** 2 + q[1] ** 2
    k = (b1 - 2 * q[0] * a[0] - 2 * q[1] * a[1]) / (2 * r)
    Qc = m * np.array([q[0] * k, q[1] * k, b2 - a[2]])
    return accel(6.0, 9.81, 0.47) - a + (1 / 6 - 1 / 5) * Qc


def test_fig07_signal_matches_numpy_oracle():
    """The δq̈ plotted in Fig. 7 at t = 0 equals a hand-coded Eq. (55)."""
    ex = get_example("spherical-pendulum")
    res = simulate(ex.problem(), make_controller("diag-smc", ex.gains["diag-smc"]), t1=1e-3,
                   dt=1e-4, save_ts=jnp.array([0.0]))
    np.testing.assert_allclose(np.asarray(res.trajectory.dqdd[0]), _numpy_dqdd0(), rtol=1e-10,
                               atol=1e-12)


def test_sign_smc_bang_bang_fig10(results):
    c = claim(results, "fig10_sign_smc_peak")
    assert c["reproduced"]
    assert abs(c["measured"]["value"] - 4.0) <= 0.05
    assert c["measured"]["sign_changes_in_window"] >= 10


def test_continuous_smc_errors_and_chattering(results):
    assert claim(results, "fig11_vs_fig08")["reproduced"]
    c = claim(results, "fig12_vs_fig09")["measured"]
    assert max(c["total_variation_diag"]) * 1e3 < min(c["total_variation_sign"])


@pytest.mark.parametrize("cid", ["fig15_gamma20_errors", "fig18_mu_errors"])
def test_tenfold_smaller_errors(results, cid):
    c = claim(results, cid)
    assert all(9.0 <= r <= 11.0 for r in c["measured"]["ratio_vs_fig11"])
    assert all(e < 5e-6 for e in c["measured"]["max_abs_error"])


def test_control_cost_insensitive_table1(results):
    c = claim(results, "table1_insensitivity")
    assert c["reproduced"] and c["measured"]["relative_spread_total"] < 1e-3
    t = results["table1"]["columns"]
    assert t["gamma2"]["paper"][:3] == [5.8207, 6.1812, 5.9120]
    assert all(np.isfinite(t[k]["measured"]).all() for k in t)


def test_triple_pendulum_claims(results):
    assert claim(results, "fig24_error_order")["measured"]["order"] == -5
    assert claim(results, "fig25_error_rate_order")["measured"]["order"] == -4
    c = claim(results, "fig27_28_smaller")["measured"]
    assert all(10 <= r <= 25 for r in c["error_ratio"] + c["error_rate_ratio"])
    assert all(r < 0.01 for r in claim(results, "fig29_effort_unchanged")["measured"]["relative_change"])
    assert claim(results, "solver_crosscheck")["measured"]["max_rel_difference"] < 0.01


def _broken(flip):
    def make(name, gains):
        c = make_controller(name, gains)
        if name == "diag-smc":  # tree_at skips the gain checks, as a bug in the law would
            c = eqx.tree_at(lambda c: getattr(c, flip), c, -getattr(c, flip))
        return c
    return make


@pytest.mark.parametrize("flip", ["gamma", "b"])
def test_claims_fail_on_a_sign_flipped_controller(out, flip):
    """The same checks on Eq. (38) with Γ → −Γ or B → −B (shares the fixture's compiled solves)."""
    s = Settings.quick()
    runs = spherical_runs(s, make=_broken(flip), log=lambda *a: None,
                          only=("sph-sign", "sph-pid", "sph-diag", "sph-diag-gamma20", "sph-diag-mu"))
    claims = {c["id"]: c for c in spherical_claims(runs, s)}
    for cid in ("fig15_gamma20_errors", "fig18_mu_errors", "table1_insensitivity"):
        assert cid not in claims or not claims[cid]["reproduced"], (flip, cid)
    assert any(r["diverged"] or max(r["metrics"]["max_abs_error"]) > 1e-3
               for n, r in runs.items() if n.startswith("sph-diag"))


def test_cli_registration():
    args = build_parser().parse_args(["reproduce", "--quick", "--out", "somewhere"])
    assert args.quick and args.out == "somewhere" and callable(args.func)


def test_claims_come_in_registry_order(results):
    """Every check of the quick run has its runs: one claim per registry entry, in order."""
    assert [c["id"] for c in results["claims"]] == [*SPHERICAL_CLAIMS, *TRIPLE_CLAIMS]


def _triple_run(name, errors, rates, cost, gamma=40.0, lambda_max=30.0, diverged=False):
    return {"name": name, "controller": "matrix-smc", "diverged": diverged, "steps": 100,
            "gains": {"gamma": gamma, "lambda_max": lambda_max, "eps": 1e-2},
            "setup": {"solver": "Dopri5", "dt": None, "rtol": 1e-8, "atol": 1e-12, "t1": 2.0},
            "metrics": {"max_abs_error": errors, "max_abs_error_rate": rates, "control_cost": cost,
                        "max_abs_control": [1.0, 1.0, 1.0]}}


def test_each_claim_check_is_a_function_of_the_runs():
    """Checks evaluated one by one on hand-made runs: pass, fail, and no claim without the runs."""
    s = Settings.quick()
    assert evaluate_claims(SPHERICAL_CLAIMS, {}, s) == [] and triple_claims({}, s) == []
    a = _triple_run("tri-g40", [4e-5, 2e-5, 1e-5], [3e-4, 1e-4, 2e-4], [1.0, 2.0, 3.0])
    c = TRIPLE_CLAIMS["fig24_error_order"]({"tri-g40": a}, s)
    assert c["id"] == "fig24_error_order" and c["reproduced"] and c["measured"]["order"] == -5
    assert "tri-g40: matrix-smc" in c["setup"] and "rtol 1e-08" in c["setup"]
    big = _triple_run("tri-g40", [2e-4, 2e-5, 1e-5], [3e-4, 1e-4, 2e-4], [1.0, 2.0, 3.0])
    assert not TRIPLE_CLAIMS["fig24_error_order"]({"tri-g40": big}, s)["reproduced"]
    same = _triple_run("tri-g400", [4e-6, 2e-6, 1e-6], [3e-5, 1e-5, 2e-5], [1.001, 2.0, 3.0], 400.0, 50.0)
    more = _triple_run("tri-g400", [4e-6, 2e-6, 1e-6], [3e-5, 1e-5, 2e-5], [1.1, 2.0, 3.0], 400.0, 50.0)
    assert TRIPLE_CLAIMS["fig29_effort_unchanged"]({"tri-g40": a, "tri-g400": same}, s)["reproduced"]
    assert not TRIPLE_CLAIMS["fig29_effort_unchanged"]({"tri-g40": a, "tri-g400": more}, s)["reproduced"]
    ratio = TRIPLE_CLAIMS["fig27_28_smaller"]({"tri-g40": a, "tri-g400": same}, s)["measured"]["rho_ratio"]
    assert ratio == pytest.approx(400 * 50 / (40 * 30))
    gone = {**same, "diverged": True}
    assert TRIPLE_CLAIMS["fig27_28_smaller"]({"tri-g40": a, "tri-g400": gone}, s) is None
    assert [c["id"] for c in triple_claims({"tri-g40": a, "tri-g400": same}, s)] == [
        "fig24_error_order", "fig25_error_rate_order", "fig27_28_smaller", "fig29_effort_unchanged"]


def test_run_setups_are_solver_settings():
    """The paper's set-ups as SolverSettings: DP5 fixed 1e-4 (5e-5 for the stiff gains), adaptive
    rtol 1e-8 / atol 1e-12 (Kvaerno5 for Γ = 400), recorded in results.json's old shape."""
    sph = {spec.name: spec.setup for spec in spherical_specs(Settings.full())}
    assert (sph["sph-diag"].dt, sph["sph-diag"].adaptive, sph["sph-diag"].solver) == (1e-4, False, "dopri5")
    assert sph["sph-diag-gamma20"].dt == 5e-5 and sph["sph-diag-long"].t1 == 40.0
    tri = {spec.name: spec.setup for spec in triple_specs(Settings.full())}
    assert (tri["tri-g40"].rtol, tri["tri-g40"].atol, tri["tri-g40"].dt) == (1e-8, 1e-12, None)
    assert tri["tri-g400"].solver == "kvaerno5" and tri["tri-g400-dopri5-probe"].t1 == 0.05
    assert setup_record(sph["sph-diag"]) == {"solver": "Dopri5", "dt": 1e-4, "t1": 10.0}
    assert list(setup_record(tri["tri-g400"])) == ["solver", "dt", "rtol", "atol", "t1"]
    assert "sph-diag-long" not in {spec.name for spec in spherical_specs(Settings.quick())}


@pytest.mark.parametrize("field, value", [("tri_rtol", 0.0), ("sph_dt", -1e-4), ("sph_long_t1", 0.0),
                                          ("tri_dp5_probe_t1", float("inf")), ("tri_t1", float("nan"))])
def test_settings_refuse_non_positive_values(field, value):
    with pytest.raises(ConfigError, match=f"Settings.{field}"):
        Settings(**{field: value})
