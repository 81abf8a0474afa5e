"""Sweeps as shards of one folder (issue 15): ``--shard K/N`` processes, then ``smcjax merge``.

The set-up is test_sweep's (spherical pendulum, diag-smc, 10 draws in chunks of 4 -> 3 chunks,
0.02 s).  Every CLI process runs with ``--cpu-devices 1``, so the one-process sweep and the shards
run the same compiled program and must agree bitwise.
"""

import json
import os
import shutil
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest

from smcjax import cli
from smcjax.errors import ConfigError
from smcjax.studies.sweep import load_results, merge_sweep, run_sweep, shard_chunks
from smcjax.studies.sweep.store import IncompleteSweepError, SweepStore, chunk_ranges, create_json_exclusive
from tests.test_sweep import CONTROLLER, REPO, SETUP, SYSTEM

ARGS = [SYSTEM, "--controller", CONTROLLER, "--draws", "10", "--chunk", "4", "--t1", "0.02", "--dt", "1e-4",
        "--seed", "7", "--no-progress", "--cpu-devices", "1"]


def smcjax_process(*args):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, "-m", "smcjax.cli", *args], cwd=REPO, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(proc):
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One single-process sweep, then shards 0/2 and 1/2 as two concurrent processes (not merged)."""
    root = tmp_path_factory.mktemp("shards")
    single, sharded = str(root / "single"), str(root / "sharded")
    finish(smcjax_process("sweep", *ARGS, "--out", single))
    procs = [smcjax_process("sweep", *ARGS, "--out", sharded, "--shard", f"{k}/2") for k in range(2)]
    outputs = [finish(p) for p in procs]
    return single, sharded, outputs


@pytest.fixture
def copy(runs, tmp_path):
    """The sharded folder as the shards left it (without what a merge wrote)."""
    out = str(tmp_path / "copy")
    shutil.copytree(runs[1], out, ignore=shutil.ignore_patterns("results.npz", "metadata.json", "summary.json"))
    return out


def test_two_shards_then_merge_equal_one_process(runs, capsys):
    single, sharded, outputs = runs
    for k, text in enumerate(outputs):
        assert f"shard {k}/2 of {sharded}: chunk(s) {chunk_ranges(shard_chunks(3, (k, 2)))}" in text
        assert "a shard writes no results.npz / summary.json" in text and f"smcjax merge {sharded}" in text
    assert sorted(os.listdir(sharded)) == ["chunks", "shards", "sweep.json"]  # nothing else from a shard
    assert sorted(os.listdir(os.path.join(sharded, "shards"))) == ["shard_0_of_2.json", "shard_1_of_2.json"]
    assert cli.main(["merge", sharded]) == 0
    assert "wrote" in capsys.readouterr().out
    a, b = load_results(single), load_results(sharded)
    assert sorted(a.arrays) == sorted(b.arrays)
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)  # bitwise, NaN-free here
    assert a.metadata["config"] == b.metadata["config"] and a.metadata["complete"] and b.metadata["complete"]
    timing = b.metadata["timing"]
    assert timing["executor"] == "shards" and timing["chunks_computed"] == 3
    assert sorted(s["shard"] for s in timing["shards"]) == ["0/2", "1/2"]
    assert {k: v for k, v in a.summary.items() if k != "timing"} == {k: v for k, v in b.summary.items()
                                                                     if k != "timing"}


def test_merge_lists_missing_and_invalid_chunks_and_exits_2(copy, capsys):
    os.remove(os.path.join(copy, "chunks", "chunk_000001.npz"))
    path = os.path.join(copy, "chunks", "chunk_000002.npz")
    with np.load(path) as z:
        data = dict(z)
    data["max_abs_error"] = data["max_abs_error"] * 0.5  # edited, checks kept
    np.savez(path, **data)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["merge", copy])
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert "2 of 3 chunk(s) missing or invalid" in err and "missing: chunk(s) 1" in err
    assert "invalid: chunk 2: its arrays do not match their checksum" in err
    assert "with --shard K/2: run (again) shard(s) K = 0, 1" in err
    assert not os.path.exists(os.path.join(copy, "results.npz"))
    with pytest.raises(IncompleteSweepError) as info:
        merge_sweep(copy)
    assert [c for c, _ in info.value.missing] == [1, 2]


def test_rerun_shard_fills_the_gap(copy):
    """A requeued array task reuses its verified chunks and recomputes only the missing one."""
    os.remove(os.path.join(copy, "chunks", "chunk_000002.npz"))
    r = run_sweep(SYSTEM, CONTROLLER, out=copy, shard=(0, 2), **SETUP)
    assert not r.complete and r.metadata["shard"]["chunks"] == [0, 2]
    assert r.metadata["timing"]["chunks_computed"] == 1 and r.metadata["resume"]["chunks_reused"] == 1
    assert merge_sweep(copy).complete


def test_shard_into_a_different_sweep_is_refused(copy, capsys):
    with pytest.raises(ConfigError, match=r"--shard: .* holds a different sweep \(differs in: seed\)"):
        run_sweep(SYSTEM, CONTROLLER, out=copy, shard="1/2", max_chunks=0, **{**SETUP, "seed": 8})
    args = [a if a != "7" else "8" for a in ARGS]
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", *args, "--out", copy, "--shard", "1/2"])
    assert exit_.value.code == 2 and "differs in: seed" in capsys.readouterr().err


def test_first_shard_creates_sweep_json_exactly_once(tmp_path):
    """16 threads race to create one file: exactly one wins, nobody sees a partial file."""
    path = str(tmp_path / "sweep.json")
    barrier, won = threading.Barrier(16), []

    def claim(i):
        barrier.wait()
        won.append((i, create_json_exclusive(path, {"writer": i, "pad": "x" * 100_000})))

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = [i for i, ok in won if ok]
    assert len(winners) == 1 and len(won) == 16
    with open(path) as f:
        assert json.load(f)["writer"] == winners[0]
    assert os.listdir(tmp_path) == ["sweep.json"]  # no temporary file left behind


def test_shards_joining_one_folder_concurrently(tmp_path):
    """SweepStore.open(join=True) from 8 threads at once: one creates, all verify; another config is refused."""
    out, config = str(tmp_path / "sweep"), {"format": "smcjax-sweep/2", "seed": 0, "draws": 10}
    barrier, errors = threading.Barrier(9), []

    def join(cfg):
        barrier.wait()
        try:
            SweepStore.open(out, cfg, "sha", resume=False, join=True)
        except ConfigError as err:
            errors.append((cfg["seed"], str(err)))

    threads = [threading.Thread(target=join, args=(config,)) for _ in range(8)]
    threads.append(threading.Thread(target=join, args=({**config, "seed": 1},)))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    with open(os.path.join(out, "sweep.json")) as f:
        winner = json.load(f)["seed"]
    # whichever configuration arrived first is the sweep; every process with the other one is refused
    assert [s for s, _ in errors] == ([1] if winner == 0 else [0] * 8)
    assert all("differs in: seed" in e for _, e in errors)


def test_shard_option_errors(tmp_path, capsys):
    out = str(tmp_path / "x")
    for extra, message in ((["--shard", "2/2"], "--shard must be K/N with integers 0 <= K < N"),
                           (["--shard", "one/2"], "--shard must be K/N"),
                           (["--shard", "0/2", "--plot"], "give --plot / --tol to 'smcjax merge DIR'"),
                           (["--shard", "0/2", "--dask-workers", "2"], "either --shard K/N or a Dask cluster"),
                           (["--scheduler", "tcp://127.0.0.1:1", "--dask-workers", "2"], "not both")):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["sweep", *ARGS, "--out", out, *extra])
        assert exit_.value.code == 2 and message in capsys.readouterr().err, extra
    with pytest.raises(ConfigError, match="--shard needs --out"):
        run_sweep(SYSTEM, CONTROLLER, shard=(0, 2), **SETUP)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["merge", str(tmp_path)])
    assert exit_.value.code == 2 and "holds no sweep.json" in capsys.readouterr().err
    assert not os.path.exists(out)


def test_jax_distributed_processes_are_refused_unless_sharded(monkeypatch, tmp_path):
    monkeypatch.setattr(jax, "process_count", lambda: 2)
    with pytest.raises(ConfigError, match=r"one of 2 jax.distributed processes.*--shard K/N"):
        run_sweep(SYSTEM, CONTROLLER, max_chunks=0, **SETUP)
    r = run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "s"), shard=(1, 2), max_chunks=0, **SETUP)
    assert not r.complete and r.metadata["shard"]["chunks"] == [1]


def test_shard_zero_writes_the_trajectories_and_merge_checks_them(tmp_path):
    kw = {**SETUP, "trajectories": 2}
    single = run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "single"), **kw)
    out = str(tmp_path / "sharded")
    assert run_sweep(SYSTEM, CONTROLLER, out=out, shard=(1, 2), **kw).trajectories is None
    assert run_sweep(SYSTEM, CONTROLLER, out=out, shard=(0, 2), **kw).trajectories is not None
    path = os.path.join(out, "trajectories.npz")
    os.rename(path, path + ".aside")
    with pytest.raises(IncompleteSweepError, match=r"(?s)trajectories.npz: missing \(shard 0 writes it.*K = 0;"):
        merge_sweep(out)
    os.rename(path + ".aside", path)
    merged = merge_sweep(out)
    for k in single.arrays:
        np.testing.assert_array_equal(merged.arrays[k], single.arrays[k], err_msg=k)
    for k in ("draw_index", "ts", "e", "u"):
        np.testing.assert_array_equal(merged.trajectories[k], single.trajectories[k], err_msg=k)
