"""Statistics with confidence (smcjax.studies.stats): Clopper–Pearson against SciPy, the bootstrap
intervals of q99 / CVaR95 (deterministic, the fast path equal to the plain resampling), ddof, and
the new keys of summary.json (every old key kept)."""

import numpy as np
import pytest

from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.studies import stats
from smcjax.studies.stats import (
    bootstrap_tail_intervals,
    clopper_pearson,
    cvar,
    describe,
    regularized_incomplete_beta,
    resample_blocks,
)
from smcjax.studies.sweep.summary import summarize_sweep

scipy_stats = pytest.importorskip("scipy.stats", reason="scipy (the test extra) checks the exact intervals")
scipy_special = pytest.importorskip("scipy.special")

CASES = [(0, 1), (1, 1), (0, 10), (10, 10), (3, 7), (1, 1000), (999, 1000), (0, 2000), (2000, 2000),
         (1999, 2000), (5000, 10000), (17, 10**6)]


@pytest.mark.parametrize("k, n", CASES)
@pytest.mark.parametrize("confidence", [0.95, 0.99])
def test_clopper_pearson_matches_scipy(k, n, confidence):
    alpha = 1 - confidence
    lo, hi = clopper_pearson(k, n, confidence)
    ref_lo = scipy_stats.beta.ppf(alpha / 2, k, n - k + 1) if k > 0 else 0.0
    ref_hi = scipy_stats.beta.ppf(1 - alpha / 2, k + 1, n - k) if k < n else 1.0
    assert lo == pytest.approx(ref_lo, rel=1e-9, abs=1e-15)
    assert hi == pytest.approx(ref_hi, rel=1e-9, abs=1e-15)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_all_of_2000_within_means_at_least_99_816_percent():
    lo, hi = clopper_pearson(2000, 2000)
    assert round(lo, 5) == 0.99816 and hi == 1.0
    assert lo == pytest.approx(0.025 ** (1 / 2000), rel=1e-15)


def test_incomplete_beta_matches_scipy():
    rng = np.random.default_rng(0)
    for a, b, x in zip(rng.uniform(0.3, 300, 40), rng.uniform(0.3, 300, 40), rng.uniform(0, 1, 40), strict=True):
        assert regularized_incomplete_beta(a, b, x) == pytest.approx(scipy_special.betainc(a, b, x),
                                                                     rel=1e-10, abs=1e-300)
    assert regularized_incomplete_beta(2.0, 3.0, 0.0) == 0.0 and regularized_incomplete_beta(2.0, 3.0, 1.0) == 1.0


def test_clopper_pearson_rejects_bad_input():
    for k, n in [(3, 2), (-1, 5), (1.5, 4)]:
        with pytest.raises(ValueError, match="clopper_pearson"):
            clopper_pearson(k, n)
    with pytest.raises(ValueError, match="confidence"):
        clopper_pearson(1, 2, 1.0)
    assert all(np.isnan(clopper_pearson(0, 0)))


def test_bootstrap_is_deterministic_and_contains_the_estimate():
    x = np.random.default_rng(1).lognormal(size=(3000, 2))
    a = bootstrap_tail_intervals(x)
    b = bootstrap_tail_intervals(x)
    for name in ("q99", "cvar95"):
        np.testing.assert_array_equal(a[name], b[name])
    for j in range(2):
        q, c = np.quantile(x[:, j], 0.99), cvar(x[:, j])
        assert a["q99"][j, 0] <= q <= a["q99"][j, 1]
        assert a["cvar95"][j, 0] <= c <= a["cvar95"][j, 1]
    other = bootstrap_tail_intervals(x, seed=stats.BOOTSTRAP_SEED + 1)
    assert not np.array_equal(other["q99"], a["q99"])


@pytest.mark.parametrize("n", [1, 2, 7, 150, 2500])
def test_bootstrap_fast_path_equals_plain_resampling(n):
    rng = np.random.default_rng(n)
    x = np.round(rng.lognormal(size=n), 1 if n > 100 else 3)  # ties included
    got = bootstrap_tail_intervals(x, resamples=300, seed=5)
    q, c = [], []
    for idx in resample_blocks(n, 300, 5):
        for row in idx:
            y = x[row]
            q.append(np.quantile(y, 0.99))
            c.append(cvar(y))
    np.testing.assert_allclose(got["q99"][0], np.quantile(q, [0.025, 0.975]), rtol=1e-12)
    np.testing.assert_allclose(got["cvar95"][0], np.quantile(c, [0.025, 0.975]), rtol=1e-12)


def test_describe_states_both_standard_deviations():
    x = np.random.default_rng(2).normal(size=50)
    d = describe(x)
    assert d["std"] == pytest.approx(np.std(x)) and d["std_ddof1"] == pytest.approx(np.std(x, ddof=1))
    assert np.isnan(describe([1.0])["std_ddof1"]) and describe([1.0])["q99_ci95"] == [1.0, 1.0]
    empty = describe([])
    assert empty["n"] == 0 and np.isnan(empty["std_ddof1"]) and all(np.isnan(empty["q99_ci95"]))


def _synthetic_sweep(n=40, n_diverged=2):
    rng = np.random.default_rng(3)
    arrays = {k: rng.lognormal(size=(n, 3)) * 1e-5 for k in METRIC_INFO}
    arrays["max_uncertainty_inf_norm"] = rng.uniform(1, 2, n)
    arrays["final_constraint_residual"] = rng.normal(size=(n, 1))
    diverged = np.zeros(n, bool)
    diverged[:n_diverged] = True
    arrays.update(diverged=diverged, nonfinite=np.zeros(n, bool), status=np.zeros(n, np.int64),
                  assume_gamma=arrays["max_uncertainty_inf_norm"] < 1.9, assumptions_held=~diverged)
    cfg = {"system": "spherical-pendulum", "controller": "diag-smc", "gains": {}, "uncertainty": {}, "seed": 0}
    meta = {"config": cfg, "status_names": ["successful"], "arrays": {}, "timing": None}
    return arrays, meta


def test_summary_keeps_old_keys_and_adds_intervals():
    arrays, meta = _synthetic_sweep()
    s = summarize_sweep(arrays, meta, {"max_abs_error": 3e-5})
    for key in ("system", "controller", "gains", "uncertainty", "seed", "draws", "valid_draws", "diverged_draws",
                "fraction_diverged", "nonfinite_draws", "status_counts", "statistics_over", "assumptions",
                "assumptions_note", "metrics", "within_tolerance", "tolerance_rule", "timing"):
        assert key in s, key
    assert s["fraction_diverged_ci95"] == list(clopper_pearson(2, 40))
    held = s["assumptions"]["assumptions_held"]
    assert held["fraction"] == 38 / 40 and held["count"] == 38 and held["ci95"] == list(clopper_pearson(38, 40))
    w = s["within_tolerance"]["max_abs_error"]
    ok = ~arrays["diverged"] & (arrays["max_abs_error"].max(1) <= 3e-5)
    assert w["fraction"] == ok.mean() and w["count"] == ok.sum() and w["draws"] == 40
    assert w["ci95"] == list(clopper_pearson(int(ok.sum()), 40))
    m = s["metrics"]["max_abs_error"]
    valid = arrays["max_abs_error"][~arrays["diverged"]]
    np.testing.assert_allclose(m["per_component"]["std_ddof1"], valid.std(0, ddof=1))
    assert len(m["per_component"]["q99_ci95"]) == 3 and len(m["max_over_components"]["cvar95_ci95"]) == 2
    assert s["confidence"]["level"] == 0.95 and "Clopper-Pearson" in s["confidence"]["fractions"]
    assert "ddof=1" in s["statistics_over"]
