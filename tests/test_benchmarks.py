"""The benchmark peers (benchmarks/) compute the same closed loop as smcjax.

benchmarks/run.py prints these differences for its timed runs; this test keeps the peers from
rotting: on a short horizon the hand-written numba loop, the SciPy solve_ivp loop and the
diffrax-vmap peer must give smcjax's metrics up to round-off (max|e| is a difference q_c − q of
O(1) numbers, so ~1e-10 of its scale; a wrong coefficient or a missing stage is > 1e-4).
"""

import importlib.util
import os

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
