"""Resume integrity of sweep folders (issue 12 item 1): a resume cannot mix sweeps.

Every chunk file carries the sweep's configuration hash, its chunk index and a checksum of its
arrays; a resume recomputes (with a warning naming the file) any chunk that fails one of them,
and refuses chunk files without ``sweep.json``.  The set-up is test_sweep's (10 draws, chunks of
4, 0.02 s); every scenario works on a copy of one finished sweep, so it recomputes one chunk.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from smcjax import cli
from smcjax.errors import ConfigError
from smcjax.studies.sweep import load_results, run_sweep
from smcjax.studies.sweep.store import CHECK_KEYS, arrays_sha256
from tests.test_sweep import CONTROLLER, REPO, SETUP, SYSTEM, assert_same

FINAL_FILES = ("sweep.json", "results.npz", "metadata.json", "summary.json")


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("resume") / "seed7")
    return run_sweep(SYSTEM, CONTROLLER, out=out, **SETUP)


@pytest.fixture
def copy(finished, tmp_path):
    out = str(tmp_path / "copy")
    shutil.copytree(finished.out, out)
    return out


def chunk(out, c):
    return os.path.join(out, "chunks", f"chunk_{c:06d}.npz")


def resume_and_check(out, finished, warning):
    """Resume ``out``: one chunk recomputed with a warning matching ``warning``, results as before."""
    with pytest.warns(RuntimeWarning, match=warning):
        r = run_sweep(SYSTEM, CONTROLLER, out=out, resume=True, **SETUP)
    assert r.metadata["timing"]["chunks_computed"] == 1
    assert [p["file"] for p in r.metadata["resume"]["recomputed"]] == [chunk(out, 1)]
    assert_same(finished.arrays, r.arrays)
    assert_same(finished.arrays, load_results(out).arrays)
    again = run_sweep(SYSTEM, CONTROLLER, out=out, resume=True, **SETUP)  # the rewritten file checks out
    assert again.metadata["timing"]["chunks_computed"] == 0 and not again.metadata["resume"]["recomputed"]


def test_chunk_files_carry_hash_index_and_checksum(finished):
    for c in range(3):
        with np.load(chunk(finished.out, c)) as z:
            data = dict(z)
        assert str(data.pop("_sweep_config_sha256")) == finished.metadata["config_sha256"]
        assert int(data.pop("_chunk_index")) == c
        assert str(data.pop("_arrays_sha256")) == arrays_sha256(data)
    with open(os.path.join(finished.out, "sweep.json")) as f:
        assert json.load(f) == finished.metadata["config"]


def test_missing_sweep_json_with_chunks_is_refused(finished, copy, capsys):
    # the case: a finished --seed 5 (here 7) sweep loses its json/npz files and is
    # resumed without --seed: it must not pass seed-7 chunks off as a seed-0 sweep
    for name in FINAL_FILES:
        os.remove(os.path.join(copy, name))
    setup = {k: v for k, v in SETUP.items() if k != "seed"}
    with pytest.raises(ConfigError, match=r"3 chunk file\(s\).*no sweep.json.*restore"):
        run_sweep(SYSTEM, CONTROLLER, out=copy, resume=True, **setup)
    with pytest.raises(ConfigError, match="no sweep.json"):  # not without --resume either
        run_sweep(SYSTEM, CONTROLLER, out=copy, **setup)
    with pytest.raises(SystemExit) as exit_:
        cli.main(["sweep", SYSTEM, "--draws", "10", "--chunk", "4", "--t1", "0.02", "--dt", "1e-4",
                  "--out", copy, "--resume", "--no-progress"])
    assert exit_.value.code == 2 and "no sweep.json" in capsys.readouterr().err
    assert sorted(os.listdir(copy)) == ["chunks"]  # nothing written


def test_chunk_from_another_sweep_is_recomputed(finished, copy, tmp_path):
    other = run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "seed8"), **{**SETUP, "seed": 8})
    assert not np.array_equal(other.arrays["param_m"], finished.arrays["param_m"])
    shutil.copy(chunk(other.out, 1), chunk(copy, 1))  # same draw indices, other seed
    resume_and_check(copy, finished, r"chunk_000001.npz: it belongs to another sweep")


def test_edited_and_resaved_chunk_is_detected(finished, copy):
    with np.load(chunk(copy, 1)) as z:
        data = dict(z)
    data["max_abs_error"] = data["max_abs_error"] * 0.5  # a "better" controller, checks kept
    np.savez(chunk(copy, 1), **data)
    resume_and_check(copy, finished, r"chunk_000001.npz: its arrays do not match their checksum")


def test_chunk_under_another_index_is_recomputed(finished, copy):
    shutil.copy(chunk(copy, 0), chunk(copy, 1))
    resume_and_check(copy, finished, r"chunk_000001.npz: it holds chunk 0, not chunk 1")


def test_truncated_chunk_is_recomputed(finished, copy):
    with open(chunk(copy, 1), "rb") as f:
        head = f.read(200)
    with open(chunk(copy, 1), "wb") as f:
        f.write(head)
    resume_and_check(copy, finished, r"chunk_000001.npz: unreadable")


def test_chunk_without_checks_is_recomputed(finished, copy):
    with np.load(chunk(copy, 1)) as z:
        data = {k: z[k] for k in z.files if k not in CHECK_KEYS}  # as an older smcjax wrote it
    np.savez(chunk(copy, 1), **data)
    resume_and_check(copy, finished, r"chunk_000001.npz: it carries no configuration hash")


def test_kill_9_then_resume_is_bitwise_identical(finished, tmp_path):
    """A real SIGKILL half-way through writing chunk 1; the resumed sweep equals the uninterrupted one."""
    out = str(tmp_path / "killed")
    script = textwrap.dedent(f"""
        import os, signal, sys
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_compilation_cache_dir", sys.argv[2])
        from smcjax.studies.sweep import store as sweep_store
        from smcjax.studies.sweep import run_sweep
        save = sweep_store.SweepStore.save_chunk

        def save_then_die(self, c, data):
            if c == 1:  # die while writing chunk 1: a partial .tmp file, no chunk_000001.npz
                with open(self.chunk_path(c) + ".tmp", "wb") as f:
                    f.write(b"PK half a file")
                os.kill(os.getpid(), signal.SIGKILL)
            save(self, c, data)

        sweep_store.SweepStore.save_chunk = save_then_die
        run_sweep({SYSTEM!r}, {CONTROLLER!r}, out=sys.argv[1], **{SETUP!r})
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script, out, jax.config.jax_compilation_cache_dir or ""],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    assert sorted(os.listdir(os.path.join(out, "chunks"))) == ["chunk_000000.npz", "chunk_000001.npz.tmp"]
    r = run_sweep(SYSTEM, CONTROLLER, out=out, resume=True, **SETUP)
    assert r.complete and r.metadata["timing"]["chunks_computed"] == 2
    assert r.metadata["resume"]["chunks_reused"] == 1
    for k in finished.arrays:
        np.testing.assert_array_equal(r.arrays[k], finished.arrays[k], err_msg=k)


def test_other_folder_states_are_refused_clearly(finished, copy, tmp_path):
    cfg = os.path.join(copy, "sweep.json")
    with open(cfg) as f:
        config = json.load(f)
    with open(cfg, "w") as f:
        json.dump({**config, "format": "smcjax-sweep/1"}, f)  # written by an older smcjax
    with pytest.raises(ConfigError, match=r"format 'smcjax-sweep/1'.*new --out"):
        run_sweep(SYSTEM, CONTROLLER, out=copy, resume=True, **SETUP)
    with open(cfg, "w") as f:
        f.write('{"format": ')
    with pytest.raises(ConfigError, match=r"cannot read .*sweep.json"):
        run_sweep(SYSTEM, CONTROLLER, out=copy, resume=True, **SETUP)
    # another chunk size is another chunk layout: refused, naming both entries
    with pytest.raises(ConfigError, match=r"different sweep.*chunk, chunk_layout"):
        run_sweep(SYSTEM, CONTROLLER, out=finished.out, resume=True, **{**SETUP, "chunk": 5})
    with pytest.raises(ConfigError, match="--tol: unknown metric 'max_error'"):
        run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "new"), tolerances={"max_error": 1.0}, **SETUP)
    with pytest.raises(ConfigError, match="--tol max_abs_error"):
        run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "new"), tolerances={"max_abs_error": 0.0}, **SETUP)
    assert not os.path.exists(tmp_path / "new")  # refused before anything is written
    with pytest.warns(RuntimeWarning, match="holds no sweep yet; starting a new one"):
        r = run_sweep(SYSTEM, CONTROLLER, out=str(tmp_path / "fresh"), resume=True, max_chunks=0, **SETUP)
    assert not r.complete and r.metadata["timing"]["chunks_computed"] == 0
