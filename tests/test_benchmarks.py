"""The benchmark peers (benchmarks/) compute the same closed loop as smcjax.

benchmarks/run.py prints these differences for its timed runs; this test keeps the peers from
rotting: on a short horizon the hand-written numba loop, the SciPy solve_ivp loop and the
diffrax-vmap peer must give smcjax's metrics up to round-off (max|e| is a difference q_c − q of
O(1) numbers, so ~1e-10 of its scale; a wrong coefficient or a missing stage is > 1e-4).
"""

import importlib.util
import os
import sys

import numpy as np
import pytest

_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks", "run.py")
_spec = importlib.util.spec_from_file_location("smcjax_benchmark_run", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

T1, DT, N = 0.02, 1e-4, 3
TOL = 1e-8


@pytest.fixture(scope="module")
def reference():
    return bench.smcjax_reference(N, T1, DT)


def _check(metrics, ref, k):
    for q in bench.COMPARED:
        assert bench.rel_diff(np.asarray(metrics[q])[:k], ref[q]) < TOL, q


def test_numba_peer_matches_smcjax(reference):
    pytest.importorskip("numba")
    res = bench.measure_numba(N, T1, DT, repeats=1)
    _check(res["metrics"], reference, N)


def test_scipy_peer_matches_smcjax(reference):
    pytest.importorskip("scipy")
    res = bench.measure_scipy(1, T1, DT, repeats=1)
    assert res["num_steps"][0] in (200, 201)  # h-steps; at most one extra round-off sliver
    _check(res["metrics"], reference, 1)


@pytest.mark.slow
def test_diffrax_vmap_peer_matches_smcjax(reference):
    res = bench.measure_diffrax(N, T1, DT, repeats=1)
    _check(res["metrics"], reference, N)


def test_horizon_rule():
    assert bench.horizon(1, 10.0, 320.0, 1e-4) == 10.0
    assert bench.horizon(1024, 10.0, 320.0, 1e-4) == 0.312
    assert bench.horizon(10**9, 10.0, 320.0, 1e-4) == pytest.approx(0.01)  # >= 100 steps


def test_rel_diff_is_scale_relative():
    assert bench.rel_diff([1.0, 2.0], [1.0, 2.0]) == 0.0
    assert bench.rel_diff([1.0, 2.2], [1.0, 2.0]) == pytest.approx(0.1)


# ---------------------------------------------------------------------------------------------
# the C peer (benchmarks/c_peer): the same closed loop in plain C, built with the system's cc

_CPEER_INIT = os.path.join(os.path.dirname(_PATH), "c_peer", "__init__.py")
_cspec = importlib.util.spec_from_file_location("smcjax_benchmark_c_peer", _CPEER_INIT)
c_peer = importlib.util.module_from_spec(_cspec)
sys.modules[_cspec.name] = c_peer  # dataclasses look their module up in sys.modules
_cspec.loader.exec_module(c_peer)

needs_cc = pytest.mark.skipif(
    not c_peer.available(),
    reason="no C compiler (`cc` not on PATH and $CC unset): the C peer cannot be built",
)

#: (workload, system, controller, gains, t1, stepping); W1-Γ20 is the paper's second Sect. 4.1 set
#: (at h = 5e-5: h = 1e-4 is outside DP5's stability region for Γ = 20, see smcjax's step guard)
_CPEER_CASES = {
    "W1-fixed": ("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], 0.05, dict(dt=1e-4)),
    "W1-G20-fixed": ("spherical-pendulum", "diag-smc", {**c_peer.PAPER_GAINS["W1"], "gamma": 20.0},
                     0.05, dict(dt=5e-5)),
    "W2-fixed": ("triple-pendulum", "matrix-smc", c_peer.PAPER_GAINS["W2"], 0.05, dict(dt=1e-5)),
    # the other controller on each system (smcjax's registry gains for them)
    "spherical-matrix-smc": ("spherical-pendulum", "matrix-smc", {"b": 10.0, "k": 5.0, "gamma": 2.0, "eps": 1e-3,
                                                                 "lambda_max": 10.0, "eta": 0.0}, 0.02, dict(dt=5e-5)),
    "triple-diag-smc": ("triple-pendulum", "diag-smc", {"b": 10.0, "k": 10.0, "gamma": 40.0, "mu_min": 0.05,
                                                       "mu_max": 0.3, "eps": 1e-2, "eta": 50.0}, 0.02, dict(dt=1e-5)),
    "W1-adaptive": ("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], 0.2,
                    dict(rtol=1e-6, atol=1e-9)),
    "W2-adaptive": ("triple-pendulum", "matrix-smc", c_peer.PAPER_GAINS["W2"], 0.2,
                    dict(rtol=1e-6, atol=1e-9)),
    "W3-adaptive": ("triple-pendulum", "matrix-smc", c_peer.PAPER_GAINS["W3"], 0.05,
                    dict(rtol=1e-6, atol=1e-9)),
}
_CPEER_METRICS = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
                  "total_variation", "integral_squared_error", "final_abs_error",
                  "max_uncertainty_inf_norm", "final_constraint_residual")


def _smcjax_runs(system, controller, gains, draws, t1, stepping):
    """smcjax.simulate per draw (dt=None for adaptive runs: diffrax's own first step)."""
    from smcjax import simulate
    from smcjax.control.controllers import make_controller
    from smcjax.systems import get_example

    ex = get_example(system)
    ctrl = make_controller(controller, gains)
    kw = dict(stepping) if "dt" in stepping else dict(stepping, dt=None)
    n = len(next(iter(draws.values())))
    return [simulate(ex.problem(actual={k: float(v[i]) for k, v in draws.items()}), ctrl, t1=t1, **kw)
            for i in range(n)]


@needs_cc
@pytest.mark.parametrize("case", list(_CPEER_CASES))
def test_c_peer_matches_smcjax_simulate(case):
    """Fixed step: the C peer's metrics equal smcjax's to ~1e-9 (round-off; a wrong term or
    stage is >= 1e-4).  Adaptive: the same accepted/rejected step counts and metrics to 1e-4
    (the step sequence is the same; only round-off in the error estimate differs)."""
    from smcjax.studies.tune import sample_draws

    system, controller, gains, t1, stepping = _CPEER_CASES[case]
    draws = {k: np.asarray(v) for k, v in sample_draws(system, 2, 0).items()}
    res = c_peer.simulate(system, controller, gains, draws, t1=t1, processes=2, **stepping)
    ref = _smcjax_runs(system, controller, gains, draws, t1, stepping)
    tol = 1e-9 if "dt" in stepping else 1e-4
    assert not res.diverged.any()
    for q in _CPEER_METRICS:
        want = np.stack([np.asarray(getattr(r.metrics, q)) for r in ref])
        assert bench.rel_diff(res.metrics[q], want) < tol, q
    steps = np.array([int(r.num_accepted_steps) for r in ref])
    rejected = np.array([int(r.num_rejected_steps) for r in ref])
    if "dt" in stepping:
        assert np.all(res.num_steps == steps) and np.all(res.num_rejected_steps == 0)
    else:
        assert np.all(np.abs(res.num_accepted_steps - steps) <= 2), (res.num_accepted_steps, steps)
        assert np.all(np.abs(res.num_rejected_steps - rejected) <= 2), (res.num_rejected_steps, rejected)
        assert rejected.sum() > 0  # the controller's reject branch is exercised


@needs_cc
def test_c_peer_split_over_processes_and_checks_input():
    """The draws split over processes give the per-draw results of one process, in order."""
    draws = {"m": np.array([6.0, 5.5, 4.5]), "g": np.array([9.81, 9.0, 8.5]), "cd": np.array([0.47, 0.6, 0.7])}
    kw = dict(t1=0.01, dt=1e-4)
    one = c_peer.simulate("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], draws, processes=1, **kw)
    three = c_peer.simulate("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], draws, processes=3, **kw)
    assert three.processes == 3 and one.processes == 1
    for q in _CPEER_METRICS:
        np.testing.assert_array_equal(one.metrics[q], three.metrics[q])
    assert one.metrics["control_cost"][0, 0] != one.metrics["control_cost"][1, 0]  # draws differ
    with pytest.raises(ValueError, match="lambda_max"):
        c_peer.simulate("triple-pendulum", "matrix-smc", {"b": 10.0, "k": 10.0, "gamma": 40.0, "eps": 1e-2},
                        {"m1": [1.0], "m2": [2.0], "m3": [3.0], "g": [9.81]}, **kw)
    adaptive = dict(t1=0.05, rtol=1e-6, atol=1e-9)
    first = {k: v[:1] for k, v in draws.items()}
    hairer = c_peer.simulate("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], first,
                             initial_step="hairer", **adaptive)
    fixed_first = c_peer.simulate("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], first, **adaptive)
    assert hairer.num_steps[0] != fixed_first.num_steps[0]  # another first step, another sequence
    assert bench.rel_diff(hairer.metrics["control_cost"], fixed_first.metrics["control_cost"]) < 1e-4
    with pytest.raises(ValueError, match="rtol and atol"):
        c_peer.simulate("spherical-pendulum", "diag-smc", c_peer.PAPER_GAINS["W1"], draws, t1=0.01, rtol=1e-6)


def test_c_peer_fixed_grid_matches_smcjax():
    from smcjax.closedloop.tableau import fixed_grid_steps

    for t1, dt in ((10.0, 1e-4), (0.05, 1e-4), (0.10005, 1e-4), (1.0, 3e-5)):
        assert c_peer.fixed_grid_steps(t1, dt) == fixed_grid_steps(0.0, t1, dt)


def test_engine_benchmark_helpers():
    spec = importlib.util.spec_from_file_location(
        "smcjax_benchmark_engine", os.path.join(os.path.dirname(_PATH), "engine.py"))
    engine = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(engine)
    assert engine.rel_diff([1.0, 2.2], [1.0, 2.0]) == pytest.approx(0.1)
    assert engine.rel_diff([np.nan], [1.0]) == np.inf
    assert engine.worst_dev({"a": [1.0], "b": [3.0]}, {"a": [1.0], "b": [2.0]}, ("a", "b")) == (0.5, "b")
    rtol, atol, _ = engine.contract_tolerances()
    assert 0 < atol < rtol < 1e-3
    assert engine.row_gains("W1-fixed", 20.0)["gamma"] == 20.0
    assert engine.row_gains("W3", 20.0)["gamma"] == 400.0
    a = engine.parse_args(["--rows", "W1-fixed", "--max-n", "diffrax=64", "--fine-dt", "W2=1e-6"])
    assert a.max_n == {"diffrax": 64} and a.fine_dt["W2"] == 1e-6 and a.fine_dt["W1-fixed"] == 2.5e-5
    assert a.cpeer_draws == engine.CPEER_DRAWS
    assert engine.parse_args(["--cpeer-draws", "W3=2"]).cpeer_draws["W3"] == 2
    rows = [dict(row="W1-fixed", engine="smcjax-fixed", N=64, ms_per_10s_traj=40.0),
            dict(row="W1-fixed", engine="cpeer", N=64, ms_per_10s_traj=20.0),
            dict(row="W1-adaptive", engine="smcjax-auto", N=64, ms_per_10s_traj=2.0),
            dict(row="W1-adaptive", engine="smcjax-dp5", N=64, error="timed out")]
    notes = engine.speedup_notes(rows)
    assert len(notes) == 2 and "20.00x faster" in notes[0] and "0.50x as fast" in notes[1]


# ---------------------------------------------------------------------------------------------
# the stiff C peers of issue 24: Rodas5P (smcjax's tableau and controller) and CVODE BDF

def _c_numbers(src: str, name: str) -> np.ndarray:
    """The numbers of ``static const double NAME... = ...;`` in the C source."""
    import re

    m = re.search(rf"static const double {name}\b[^=]*=\s*(.*?);", src, re.S)
    assert m, name
    return np.array([float(x) for x in re.findall(r"[-+]?\d+\.\d*(?:e[-+]?\d+)?", m.group(1))])


def test_c_rodas5p_tableau_is_smcjax_tableau():
    """The C program's Rodas5P coefficients are smcjax's, digit for digit (so the two take the
    same steps), in the W-transformed form; the d_i h ∂f/∂t terms are dropped in C."""
    import re

    from smcjax.batch.rosenbrock import rosenbrock_tableau

    tab = rosenbrock_tableau("rodas5p")
    with open(c_peer.SOURCE) as f:
        src = f.read()
    s = int(re.search(r"#define RS (\d+)", src).group(1))
    assert s == tab.stages
    assert _c_numbers(src, "RG")[0] == tab.gamma
    for name, field in (("RA", "a"), ("RC", "C")):
        np.testing.assert_array_equal(_c_numbers(src, name).reshape(s, s), np.asarray(getattr(tab, field)))
    np.testing.assert_array_equal(_c_numbers(src, "RB"), np.asarray(tab.b))
    np.testing.assert_array_equal(_c_numbers(src, "RE"), np.asarray(tab.e))


@needs_cc
def test_c_rodas5p_takes_the_steps_of_smcjax_rosenbrock_kernel():
    """W2 (stiff triple pendulum, paper gains), 2 draws × 0.2 s at rtol 1e-7: the C Rodas5P takes
    the accepted and rejected steps of ``simulate_batch(method="adaptive",
    adaptive_method="rodas5p")`` and gives its metrics to ~1e-7 (its Jacobian is a forward
    difference, smcjax's exact), Σ|Δu| to 1e-3 (a stiff u's increments amplify that)."""
    import jax.numpy as jnp

    from smcjax.batch import example_builder, simulate_batch
    from smcjax.control.controllers import make_controller
    from smcjax.studies.tune import sample_draws
    from smcjax.systems import get_example

    draws = {k: np.asarray(v) for k, v in sample_draws("triple-pendulum", 2, 0).items()}
    gains = c_peer.PAPER_GAINS["W2"]
    kw = dict(t1=0.2, rtol=1e-7, atol=1e-10)
    res = c_peer.simulate("triple-pendulum", "matrix-smc", gains, draws, method="rodas5p", **kw)
    ref = simulate_batch(example_builder(get_example("triple-pendulum")),
                         {k: jnp.asarray(v) for k, v in draws.items()}, make_controller("matrix-smc", gains),
                         method="adaptive", adaptive_method="rodas5p", **kw)
    assert not res.diverged.any()
    np.testing.assert_allclose(res.num_accepted_steps, np.asarray(ref.num_accepted_steps), atol=1)
    np.testing.assert_allclose(res.num_rejected_steps, np.asarray(ref.num_rejected_steps), atol=1)
    assert res.num_rejected_steps.sum() > 0
    for q in _CPEER_METRICS:
        tol = 1e-3 if q == "total_variation" else 1e-5
        assert bench.rel_diff(res.metrics[q], np.asarray(getattr(ref.metrics, q))) < tol, q


@needs_cc
def test_cvode_peer_converges_to_the_fine_reference():
    """CVODE BDF at rtol 1e-10 gives the converged metrics of fixed-step DP5 at h = 2.5e-6 (W2,
    2 draws × 0.2 s) to 1e-3, in far fewer steps; an unknown method is refused by name."""
    if not c_peer.cvode_available():
        pytest.skip("SUNDIALS CVODES is not installed (Debian: libsundials-dev; or set $SUNDIALS_DIR)")
    from smcjax.studies.tune import sample_draws

    draws = {k: np.asarray(v) for k, v in sample_draws("triple-pendulum", 2, 0).items()}
    gains = c_peer.PAPER_GAINS["W2"]
    res = c_peer.simulate("triple-pendulum", "matrix-smc", gains, draws, t1=0.2, rtol=1e-10, atol=1e-13,
                          method="cvode-bdf")
    fine = c_peer.simulate("triple-pendulum", "matrix-smc", gains, draws, t1=0.2, dt=2.5e-6)
    assert not res.diverged.any() and np.all(res.num_accepted_steps < fine.num_steps / 10)
    for q in _CPEER_METRICS:
        if q != "total_variation":  # Σ|Δu| depends on where the steps end
            assert bench.rel_diff(res.metrics[q], fine.metrics[q]) < 1e-3, q
    with pytest.raises(ValueError, match="method must be one of"):
        c_peer.simulate("triple-pendulum", "matrix-smc", gains, draws, t1=0.2, rtol=1e-6, atol=1e-9,
                        method="radau")
