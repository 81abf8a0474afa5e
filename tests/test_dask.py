"""Sweeps on a local Dask cluster (issue 15): chunks as tasks, the driver the single writer.

Two single-threaded worker processes (one JAX CPU device each) against the same sweep computed
in this process on one device: bitwise equal, also when a worker is killed (SIGKILL) the first
time it starts a given chunk, which Dask then runs again on a live worker.  24 draws in chunks
of 4 (6 chunks), 0.02 s: the chunk program is test_sweep's.
"""

import os
import signal
import sys

import jax
import numpy as np
import pytest

from smcjax import cli
from smcjax.studies.sweep import load_results, run_sweep
from smcjax.studies.sweep import store as sweep_store
from smcjax.studies.sweep.distributed import TASK_PREFIX, dask_client
from tests.test_sweep import CONTROLLER, SETUP, SYSTEM

DASK_SETUP = {**SETUP, "draws": 24}
KILLED_CHUNK = 3


@pytest.fixture(scope="module")
def reference():
    if len(jax.local_devices()) != 1:
        pytest.skip("the reference sweep is computed on one device, as the workers compute")
    return run_sweep(SYSTEM, CONTROLLER, **DASK_SETUP)


def assert_bitwise(ref, r):
    assert r.complete and sorted(ref.arrays) == sorted(r.arrays)
    np.testing.assert_array_equal(r.arrays["draw_index"], np.arange(DASK_SETUP["draws"]))  # each once, in order
    for k in ref.arrays:
        np.testing.assert_array_equal(r.arrays[k], ref.arrays[k], err_msg=k)


def count_saves(monkeypatch) -> list[int]:
    saved = []
    save = sweep_store.SweepStore.save_chunk

    def counting(self, c, data):
        saved.append(c)
        save(self, c, data)

    monkeypatch.setattr(sweep_store.SweepStore, "save_chunk", counting)
    return saved


def test_local_cluster_is_bitwise_the_local_sweep(reference, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    local = run_sweep(SYSTEM, CONTROLLER, trajectories=2, **DASK_SETUP)  # e(t), u(t) computed here
    saved = count_saves(monkeypatch)
    out = str(tmp_path / "dask")
    with dask_client(workers=2) as client:
        r = run_sweep(SYSTEM, CONTROLLER, out=out, client=client, trajectories=2, **DASK_SETUP)
    assert_bitwise(reference, r)
    for k in ("draw_index", "ts", "e", "u"):
        np.testing.assert_array_equal(r.trajectories[k], local.trajectories[k], err_msg=k)
    assert sorted(saved) == list(range(6))  # the driver wrote every chunk, once
    t = r.metadata["timing"]
    assert t["executor"] == "dask" and t["chunks_computed"] == 6 and all("/cpu:0" in d for d in t["devices"])
    assert_bitwise(reference, load_results(out))


class KillOnce:
    """Worker plugin: SIGKILL the worker process the first time it starts chunk ``chunk`` (a marker file)."""

    def __init__(self, marker: str, chunk: int):
        self.marker, self.chunk = marker, chunk

    def setup(self, worker):
        pass

    def teardown(self, worker):
        pass

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and str(key).startswith(f"{TASK_PREFIX}-{self.chunk}-"):
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)


def test_killed_worker_loses_nothing(reference, tmp_path, monkeypatch):
    distributed = pytest.importorskip("distributed")
    import cloudpickle  # a dependency of distributed: ship the plugin by value to the workers

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    saved = count_saves(monkeypatch)
    marker, out = str(tmp_path / "killed"), str(tmp_path / "dask")
    plugin = type("KillOncePlugin", (KillOnce, distributed.WorkerPlugin), {})(marker, KILLED_CHUNK)
    try:
        with dask_client(workers=2) as client:
            client.register_plugin(plugin, name="kill-once")
            pids = set(client.run(os.getpid).values())
            r = run_sweep(SYSTEM, CONTROLLER, out=out, client=client, **DASK_SETUP)
            after = set(client.run(os.getpid).values())
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    with open(marker) as f:
        killed = int(f.read())
    assert killed in pids and killed not in after  # a worker really died mid-run (and was replaced)
    assert_bitwise(reference, r)
    assert sorted(saved) == list(range(6))  # nothing lost, nothing written twice


def test_without_dask_the_options_name_the_extra(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    for option in (["--dask-workers", "2"], ["--scheduler", "tcp://127.0.0.1:8786"]):
        with pytest.raises(SystemExit) as exit_:
            cli.main(["sweep", SYSTEM, "--draws", "4", "--t1", "0.02", "--out", str(tmp_path / "x"), *option])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and "pip install 'smcjax[dask]'" in err and option[0] in err
    assert not os.path.exists(tmp_path / "x")
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", SYSTEM, "--draws", "4", "--t1", "0.02", "--out", str(tmp_path / "x"),
                  "--dask-workers", "0"])
    assert exit_.value.code == 2 and "--dask-workers must be an integer >= 1" in capsys.readouterr().err
