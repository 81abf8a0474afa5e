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
import numpy as np
import pytest

from smcjax.control.controllers import make_controller
from smcjax.plots.paper import paper_figures
from smcjax.studies.reproduce import Settings, reproduce, spherical_claims, spherical_runs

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
    import jax.numpy as jnp

    from smcjax.closedloop.simulate import simulate
    from smcjax.systems import get_example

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
    from smcjax.cli import build_parser

    args = build_parser().parse_args(["reproduce", "--quick", "--out", "somewhere"])
    assert args.quick and args.out == "somewhere" and callable(args.func)
