"""The sweep's program cache (issue 15): a second process loads the traced chunk program instead of tracing.

JAX's persistent compilation cache is keyed by the lowered program, so a hit still pays the
trace; :class:`~smcjax.studies.sweep.evaluate.ChunkEvaluator` keeps the traced program as a
``jax.export`` artefact.  Loaded or traced, it must compute bitwise what the plain ``jax.jit``
path computes.
"""

import dataclasses
import os
import pathlib

import jax
import numpy as np
import pytest

from smcjax.studies.sweep import evaluate as sweep_eval
from smcjax.studies.sweep.config import make_setup
from smcjax.studies.sweep.evaluate import ChunkEvaluator, compute_chunk, program_key, traced_sources
from tests.test_sweep import CONTROLLER, SETUP, SYSTEM


def test_traced_sources_are_the_whole_package():
    """The digest covers every source file of the package (and the model files it ships), so moving
    a helper between modules can never leave a stale traced program in use."""
    package = pathlib.Path(sweep_eval.__file__).resolve().parents[2]  # .../smcjax, whatever the checkout is called
    names = {p.resolve().relative_to(package).as_posix() for p in traced_sources()}
    for needed in ("closedloop/simulate.py", "batch/fixed_step.py", "batch/engine.py", "control/controllers.py",
                   "systems/spherical_pendulum.py", "model/problem.py", "studies/sweep/evaluate.py",
                   "studies/tune/training.py", "cli/main.py", "systems/models/two_link_arm.xml"):
        assert needed in names, needed
    assert not any("__pycache__" in n for n in names)


def test_program_cache_stores_loads_and_matches_plain_jit(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep_eval, "program_cache_dir", lambda: str(tmp_path))
    # (the sources as imported: another process editing the work tree must not turn "stored" into "not stored")
    monkeypatch.setattr(sweep_eval, "source_digest", lambda: sweep_eval.IMPORT_SOURCE_DIGEST)
    kw = {k: v for k, v in SETUP.items() if k != "progress"}
    setup = make_setup(SYSTEM, CONTROLLER, **kw)
    key = program_key(setup, "test_program_cache")
    assert key is not None and key != program_key(setup, "another evaluator")

    # XLA's loop: a sweep's default generated-C loop calls back into the host, which jax.export cannot
    # serialise (test_the_generated_c_loop_is_not_cached_and_says_why)
    xla = dataclasses.replace(setup.engine, backend="xla")

    def evaluator(program):
        return ChunkEvaluator(setup.example, setup.controller, xla, setup.layout.per_chunk, setup.names,
                              program_key=program)

    idx = setup.layout.indices(0)
    plain = evaluator(None)
    expected = compute_chunk(setup, plain, idx)
    assert plain.program_cache == "off" and os.listdir(tmp_path) == []
    results = {}
    for status in ("stored", "hit"):
        ev = evaluator(key)
        results[status] = compute_chunk(setup, ev, idx)
        assert ev.program_cache == status
        assert os.listdir(tmp_path) == [f"{key}.jaxexport"]
        for k in expected:
            np.testing.assert_array_equal(results[status][k], expected[k], err_msg=f"{status}: {k}")
    with open(tmp_path / f"{key}.jaxexport", "wb") as f:
        f.write(b"not a program")
    ev = evaluator(key)
    with pytest.warns(RuntimeWarning, match="program cache: ignoring .*jaxexport"):
        results["damaged"] = compute_chunk(setup, ev, idx)  # ignored, and the program traced again
    assert ev.program_cache == "stored"
    np.testing.assert_array_equal(results["damaged"]["max_abs_error"], expected["max_abs_error"])


def test_hand_made_examples_are_not_cached_on_disk():
    kw = {k: v for k, v in SETUP.items() if k != "progress"}
    setup = make_setup(SYSTEM, CONTROLLER, **kw)
    copy = dataclasses.replace(setup.example, nominal_params={**setup.example.nominal_params, "m": 2.0})
    assert program_key(dataclasses.replace(setup, example=copy), "k") is None
    assert jax.config.jax_enable_x64


class FakeExported:
    def serialize(self):
        return b"program"


def test_store_program_only_for_the_code_this_process_runs(tmp_path, monkeypatch):
    path = str(tmp_path / "cache" / "k.jaxexport")
    monkeypatch.setattr(sweep_eval, "source_digest", lambda: "edited since import")
    assert sweep_eval._store_program(path, FakeExported()) == "not stored (smcjax sources changed since import)"
    assert not os.path.exists(path)
    monkeypatch.setattr(sweep_eval, "source_digest", lambda: sweep_eval.IMPORT_SOURCE_DIGEST)
    (tmp_path / "file").write_text("")
    assert sweep_eval._store_program(str(tmp_path / "file" / "k.jaxexport"), FakeExported()).startswith("not stored")
    assert sweep_eval._store_program(path, FakeExported()) == "stored"
    assert open(path, "rb").read() == b"program" and os.listdir(tmp_path / "cache") == ["k.jaxexport"]


def test_the_generated_c_loop_is_not_cached_and_says_why(tmp_path, monkeypatch):
    """With the sweep's default fixed-step loop as generated C (a host callback), the program cache
    reports itself unavailable, with the reason, and the chunk is computed all the same."""
    from smcjax.batch._native import available

    if not available()[0]:
        pytest.skip("no C compiler: the sweep runs XLA's loop")
    monkeypatch.setattr(sweep_eval, "program_cache_dir", lambda: str(tmp_path))
    kw = {k: v for k, v in SETUP.items() if k != "progress"}
    setup = make_setup(SYSTEM, CONTROLLER, **kw)
    assert setup.engine.backend == "auto"
    ev = ChunkEvaluator(setup.example, setup.controller, setup.engine, setup.layout.per_chunk, setup.names,
                        program_key=program_key(setup, "test_program_cache_c"))
    out = compute_chunk(setup, ev, setup.layout.indices(0))
    assert ev.program_cache.startswith("unavailable (") and "host_callback" in ev.program_cache
    assert os.listdir(tmp_path) == [] and np.all(np.isfinite(out["max_abs_error"]))
