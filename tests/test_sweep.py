"""Monte-Carlo sweeps: determinism of draws, chunking, resume, devices, planted divergence, stats.

One small set-up is shared: the spherical pendulum with the paper's diagonal SMC over 0.02 s
(200 steps of h = 1e-4), 10 draws in chunks of 4 (the last one partial).
"""

import json
import os
import statistics
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from smcjax import cli
from smcjax.studies.stats import cvar, describe, fraction_within
from smcjax.studies.sweep import assumption_flags, load_results, run_sweep, summarize_sweep
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet, standard_draws

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETUP = dict(draws=10, chunk=4, t1=0.02, dt=1e-4, seed=7, progress=False)
SYSTEM, CONTROLLER = "spherical-pendulum", "diag-smc"
COMPARED = ("param_m", "param_g", "param_cd", "max_abs_error", "control_cost", "total_variation",
            "final_abs_error", "max_uncertainty_inf_norm", "diverged", "status", "num_steps",
            "mass_norm2", "assumptions_held")


def assert_same(a, b, keys=COMPARED, rows=slice(None)):
    for k in keys:
        np.testing.assert_array_equal(np.asarray(a[k])[rows], np.asarray(b[k])[rows], err_msg=k)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sweep") / "base")
    return run_sweep(SYSTEM, CONTROLLER, out=out, tolerances={"max_abs_error": 2e-6}, **SETUP)


# ----------------------------------------------------------------------------- draws


def test_draws_depend_on_index_only():
    u = UncertaintySet(("m", "g", "cd"), {"m": 5.0, "g": 9.0, "cd": 0.6}, {"m": 0.2, "cd": 0.25})
    full = u.sample(3, np.arange(12))
    part = u.sample(3, np.array([11, 4]))
    for k in full:
        np.testing.assert_array_equal(part[k], full[k][[11, 4]])
    assert np.all(full["g"] == 9.0)  # no spread: stays at the centre
    assert np.all(np.abs(full["m"] / 5.0 - 1) <= 0.2) and np.all(np.abs(full["cd"] / 0.6 - 1) <= 0.25)
    assert not np.array_equal(u.sample(4, np.arange(12))["m"], full["m"])  # the seed matters


def test_standard_draws_have_the_right_moments():
    n = 20_000
    xu = standard_draws(0, np.arange(n), 2, "uniform")
    assert np.all(np.abs(xu) < 1)
    np.testing.assert_allclose(xu.mean(0), 0.0, atol=0.02)
    np.testing.assert_allclose(xu.var(0), 1 / 3, rtol=0.03)
    xn = standard_draws(0, np.arange(n), 2, "normal")
    assert np.all(np.abs(xn) <= 3.0)
    nd = statistics.NormalDist()
    var_trunc = 1 - 2 * 3 * nd.pdf(3) / (nd.cdf(3) - nd.cdf(-3))  # N(0,1) cut at ±3
    np.testing.assert_allclose(xn.var(0), var_trunc, rtol=0.03)
    np.testing.assert_allclose(np.corrcoef(xu.T)[0, 1], 0.0, atol=0.03)  # independent streams


def test_bad_uncertainty_input_is_named():
    names, c = ("m", "g", "cd"), {"m": 5.0, "g": 9.0, "cd": 0.6}
    with pytest.raises(ValueError, match="unknown parameter.*mass"):
        UncertaintySet(names, c, {"mass": 0.1})
    with pytest.raises(ValueError, match=r"m=1.0.*\[0, 1\)"):
        UncertaintySet(names, c, {"m": 1.0})
    with pytest.raises(ValueError, match="1/3"):
        UncertaintySet(names, c, {"m": 0.4}, "normal")
    with pytest.raises(ValueError, match="dist"):
        UncertaintySet(names, c, {"m": 0.1}, "cauchy")
    with pytest.raises(ValueError, match="seed"):
        run_sweep(SYSTEM, CONTROLLER, draws=2, seed=-1)
    with pytest.raises(ValueError, match="--chunk"):
        run_sweep(SYSTEM, CONTROLLER, draws=2, chunk=0)


def test_default_spreads_contain_the_paper_draws():
    from smcjax.systems import get_example

    for name, spread in DEFAULT_SPREADS.items():
        ex = get_example(name)
        bounds = UncertaintySet(ex.actual_keys, ex.nominal_params, spread).bounds()
        for k, v in ex.actual_params.items():
            assert bounds[k][0] <= v <= bounds[k][1], (name, k)


# ----------------------------------------------------------------------------- sweeps


def test_base_sweep_is_sane(base):
    a = base.arrays
    assert a["max_abs_error"].shape == (10, 3) and a["final_constraint_residual"].shape == (10, 2)
    assert not a["diverged"].any() and np.all(a["status"] == 0) and np.all(a["num_steps"] == 200)
    np.testing.assert_array_equal(a["draw_index"], np.arange(10))
    # the draws are those of the uncertainty set (chunking does not enter)
    u = UncertaintySet(("m", "g", "cd"), {"m": 5.0, "g": 9.0, "cd": 0.6},
                       DEFAULT_SPREADS[SYSTEM])
    np.testing.assert_array_equal(a["param_m"], u.sample(7, np.arange(10))["m"])
    assert base.metadata["timing"]["chunks_computed"] == 3


def test_same_draw_same_result_as_single_simulate(base):
    import jax

    from smcjax import get_example, make_controller, simulate

    ex = get_example(SYSTEM)
    i = 5
    p = {k: base.arrays[f"param_{k}"][i] for k in ("m", "g", "cd")}
    r = jax.jit(lambda: simulate(ex.problem(actual=p), make_controller(CONTROLLER, ex.gains[CONTROLLER]),
                                 t1=0.02, dt=1e-4))()
    np.testing.assert_allclose(base.arrays["max_abs_error"][i], r.metrics.max_abs_error, rtol=1e-8)
    np.testing.assert_allclose(base.arrays["control_cost"][i], r.metrics.control_cost, rtol=1e-8)


def test_chunked_equals_unchunked(base):
    one = run_sweep(SYSTEM, CONTROLLER, **{**SETUP, "chunk": 10})
    assert one.metadata["timing"]["chunks_computed"] == 1
    assert_same(base.arrays, one.arrays)


def test_resume_after_interruption_equals_uninterrupted(base, tmp_path):
    out = str(tmp_path / "resumed")
    part = run_sweep(SYSTEM, CONTROLLER, out=out, max_chunks=1, **SETUP)
    assert not part.complete and not os.path.exists(os.path.join(out, "results.npz"))
    assert sorted(os.listdir(os.path.join(out, "chunks"))) == ["chunk_000000.npz"]
    # a kill during a write leaves only a .tmp file: it must be ignored
    with open(os.path.join(out, "chunks", "chunk_000001.npz.tmp"), "wb") as f:
        f.write(b"half a file")
    with pytest.raises(ValueError, match="--resume"):
        run_sweep(SYSTEM, CONTROLLER, out=out, **SETUP)
    with pytest.raises(ValueError, match="different sweep.*seed"):
        run_sweep(SYSTEM, CONTROLLER, out=out, resume=True, **{**SETUP, "seed": 8})
    full = run_sweep(SYSTEM, CONTROLLER, out=out, resume=True, **SETUP)
    assert full.complete and full.metadata["timing"]["chunks_computed"] == 2
    assert_same(base.arrays, full.arrays)
    loaded = load_results(out)
    assert_same(base.arrays, loaded.arrays)


def test_planted_diverging_draw_is_flagged_and_spoils_nothing(base):
    params = {k: base.arrays[f"param_{k}"].copy() for k in ("m", "g", "cd")}
    bad = 5
    params["m"][bad] = 1e-4  # a 0.1 g bob: M_a⁻¹ M u is 5e4 times too strong -> explicit RK blows up
    r = run_sweep(SYSTEM, CONTROLLER, params=params, **{k: v for k, v in SETUP.items() if k != "seed"},
                  tolerances={"max_abs_error": 2e-6})
    d = r.arrays["diverged"]
    assert d[bad] and d.sum() == 1
    assert r.arrays["nonfinite"][bad] or r.arrays["status"][bad] != 0
    assert not r.arrays["assumptions_held"][bad]
    good = np.arange(10) != bad
    assert_same(base.arrays, r.arrays, keys=[k for k in COMPARED if k != "param_m"], rows=good)
    s = r.summary
    assert s["diverged_draws"] == 1 and s["valid_draws"] == 9
    mx = s["metrics"]["max_abs_error"]["per_component"]["max"]
    np.testing.assert_allclose(mx, base.arrays["max_abs_error"][good].max(0))  # finite, bad excluded
    frac = np.mean(np.max(base.arrays["max_abs_error"], 1)[good] <= 2e-6) * 9 / 10
    assert s["within_tolerance"]["max_abs_error"]["fraction"] == pytest.approx(frac)


def test_two_devices_equal_one(tmp_path):
    """The XLA kernel sharded over two host devices against one device.  (The default forward sweep of a
    small system runs the generated-C loop, which splits the draws over the cores itself on one device.)"""
    script = textwrap.dedent(f"""
        import os, sys, json
        import numpy as np
        import jax
        jax.config.update("jax_enable_x64", True)
        assert jax.device_count() == 2, jax.devices()
        from smcjax.studies.sweep import run_sweep
        r = run_sweep({SYSTEM!r}, {CONTROLLER!r}, backend="xla", **{SETUP!r})
        assert len(r.metadata["timing"]["devices"]) == 2, r.metadata["timing"]["devices"]
        np.savez(sys.argv[1], **r.arrays)
    """)
    base = run_sweep(SYSTEM, CONTROLLER, backend="xla", **SETUP)
    assert len(base.metadata["timing"]["devices"]) == 1
    path = str(tmp_path / "two.npz")
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script, path], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with np.load(path) as z:
        two = dict(z)
    # Flags, statuses and step counts are identical; floating-point metrics agree to round-off.
    # They are bitwise identical with lower_linalg=False (XLA's library calls); the elementwise
    # rewrite of smcjax.batch._lowering leaves instruction selection (FMA contraction) to each compile, and
    # the 2-device program is a separate compile (measured: <= 3e-15 relative).
    exact = [k for k in COMPARED if not np.issubdtype(np.asarray(two[k]).dtype, np.floating)]
    assert_same(base.arrays, two, keys=exact)
    for k in set(COMPARED) - set(exact):
        np.testing.assert_allclose(two[k], base.arrays[k], rtol=1e-12, atol=0, err_msg=k)


# ----------------------------------------------------------------------------- statistics


def test_describe_against_numpy():
    x = np.arange(1.0, 101.0)
    d = describe(x)
    assert d["cvar95"] == pytest.approx(98.0)  # q95 = 95.05 -> mean(96..100)
    assert d["q50"] == np.median(x) and d["max"] == 100 and d["std"] == pytest.approx(np.std(x))
    rng = np.random.default_rng(1)
    y = rng.lognormal(size=1001)
    d = describe(y)
    ys = np.sort(y)
    for q in (50, 90, 95, 99):
        assert d[f"q{q}"] == pytest.approx(np.percentile(y, q))
    assert d["cvar95"] == pytest.approx(ys[ys >= np.percentile(y, 95)].mean())
    assert cvar(y) >= d["q95"] and d["mean"] == pytest.approx(y.mean())


def test_fraction_within_counts_diverged_as_outside():
    v = np.array([[1e-5, 2e-5], [3e-4, 1e-6], [1e-6, np.nan], [1e-7, 1e-7]])
    valid = np.array([True, True, True, False])
    assert fraction_within(v, valid, 1e-4) == 0.25  # row 0 only: 1 over tol, 2 NaN, 3 diverged
    with pytest.raises(ValueError, match="tolerance"):
        fraction_within(v, valid, 0.0)


def test_summary_against_numpy(base):
    a = base.arrays
    s = base.summary
    e = a["max_abs_error"]
    m = s["metrics"]["max_abs_error"]
    assert m["components"] == ["x", "y", "z"]
    np.testing.assert_allclose(m["per_component"]["mean"], e.mean(0))
    np.testing.assert_allclose(m["per_component"]["std"], e.std(0))
    np.testing.assert_allclose(m["per_component"]["q99"], np.percentile(e, 99, axis=0))
    emax = e.max(1)
    assert m["max_over_components"]["q90"] == pytest.approx(np.percentile(emax, 90))
    assert m["max_over_components"]["cvar95"] == pytest.approx(emax[emax >= np.percentile(emax, 95)].mean())
    assert s["within_tolerance"]["max_abs_error"]["fraction"] == pytest.approx(np.mean(emax <= 2e-6))
    with open(os.path.join(base.out, "summary.json")) as f:
        on_disk = json.load(f)
    assert on_disk["metrics"]["max_abs_error"] == json.loads(json.dumps(m))
    with pytest.raises(ValueError, match="unknown metric"):
        summarize_sweep(a, base.metadata, {"max_error": 1.0})


def test_assumptions_against_direct_evaluation(base):
    a = base.arrays
    inv_m = 1.0 / a["param_m"]  # spherical pendulum: M_a = m_a I (Eq. (50))
    np.testing.assert_allclose(a["mass_inv_diag_min"], np.repeat(inv_m[:, None], 3, 1), rtol=1e-14)
    np.testing.assert_allclose(a["mass_norm2"], a["param_m"], rtol=1e-12)
    g = {"gamma": 2.0, "mu_min": 0.1, "mu_max": 0.3}  # the paper's Sect. 4.1 gains
    expect = (a["max_uncertainty_inf_norm"] < 2.0) & (0.1 < inv_m) & (inv_m < 0.3)
    np.testing.assert_array_equal(a["assumptions_held"], expect)
    assert base.summary["assumptions"]["assumptions_held"]["fraction"] == pytest.approx(expect.mean())
    # tighter bounds make Eq. (29) fail where 1/m_a >= 0.2
    f = assumption_flags(a, "sign-smc", {**g, "mu_max": 0.2})
    np.testing.assert_array_equal(f["assume_mass"], inv_m < 0.2)
    # matrix SMC: ‖M_a‖₂ < λ_M (Eq. (41)); PID: no assumption
    f = assumption_flags(a, "matrix-smc", {"gamma": 2.0, "lambda_max": 5.0})
    np.testing.assert_array_equal(f["assume_mass"], a["param_m"] < 5.0)
    assert assumption_flags(a, "pid", {"kp": -1, "ki": -1, "kd": -1}) == {}


def test_results_file_loads_without_smcjax(base):
    script = textwrap.dedent("""
        import sys, json
        sys.modules["smcjax"] = None  # any import of smcjax now fails
        import numpy as np
        with np.load(sys.argv[1], allow_pickle=False) as z:
            meta = json.loads(str(z["metadata_json"]))
            m = z["max_abs_error"]
            p = z["param_m"]
        cfg = meta["config"]
        assert m.shape == (10, 3) and p.shape == (10,)
        assert cfg["seed"] == 7 and cfg["controller"] == "diag-smc" and cfg["gains"]["gamma"] == 2.0
        assert meta["arrays"]["max_abs_error"]["components"] == ["x", "y", "z"]
        assert meta["arrays"]["param_m"]["unit"] == "kg"
        assert "jax" in meta["versions"] and "diffrax" in meta["versions"]
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script, os.path.join(base.out, "results.npz")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]


def test_cli_sweep_with_plot(base, tmp_path, capsys):
    out = str(tmp_path / "cli")
    rc = cli.main(["sweep", SYSTEM, "--draws", "10", "--chunk", "4", "--t1", "0.02", "--dt", "1e-4",
                   "--seed", "7", "--out", out, "--tol", "max_abs_error=2e-6", "--plot",
                   "--trajectories", "3", "--traj-points", "11", "--no-progress"])
    assert rc == 0
    r = load_results(out)
    assert_same(base.arrays, r.arrays)
    assert r.trajectories["e"].shape == (3, 11, 3)
    np.testing.assert_allclose(np.abs(r.trajectories["e"]).max(1), base.arrays["max_abs_error"][:3],
                               rtol=0.2)  # saved at 11 points vs every step: same size
    for f in ("error_bands", "metric_histograms", "max_abs_error_vs_parameters"):
        assert os.path.getsize(os.path.join(out, "figures", f + ".png")) > 1000
    text = capsys.readouterr().out
    assert "fraction max_abs_error <= 2e-06" in text
    with pytest.raises(SystemExit):
        cli.main(["sweep", SYSTEM, "--draws", "4", "--spread", "m0.1", "--out", str(tmp_path / "x")])


def test_use_cpu_devices_splits_the_host_before_jax_starts():
    script = ("import jax\nfrom smcjax.studies.sweep import use_cpu_devices\nuse_cpu_devices(3)\n"
              "assert jax.device_count() == 3, jax.devices()\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with pytest.raises(ValueError, match="--cpu-devices"):
        from smcjax.studies.sweep import use_cpu_devices

        use_cpu_devices(0)
