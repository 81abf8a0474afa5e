"""Systems known by their content (issue 19): records, rebuilds in a fresh process, content-keyed caches.

A study file's sweep records where its system came from (``system_source``: the file and a
SHA-256 of the files it reads); ``smcjax merge`` in a fresh process rebuilds it from there, and an
edited file is refused rather than silently merged.  The compile caches key on the content, so a
notebook that edits a study file and sweeps again gets a new program.
"""

import json
import os
import shutil

import numpy as np
import pytest

from smcjax import cli
from smcjax.errors import ConfigError
from smcjax.studies.sweep import evaluate as sweep_eval
from smcjax.studies.sweep import load_results
from smcjax.studies.sweep.config import make_setup, setup_from_config
from smcjax.studies.tune import training_defaults, tune
from smcjax.systems import get_example, make_example, resolve_system, system_from_record, system_key, system_record
from smcjax.systems.loader import package_file
from tests.test_shards import finish, smcjax_process

STUDY = package_file("smcjax", "systems/models/two_link_arm.toml")
MODEL = package_file("smcjax", "systems/models/two_link_arm.xml")


@pytest.fixture
def study(tmp_path):
    """A copy of the shipped two-link-arm study file and its model, free to edit."""
    for path in (STUDY, MODEL):
        shutil.copy(path, tmp_path)
    return str(tmp_path / os.path.basename(STUDY))


def _edit(path, old, new):
    with open(path) as f:
        text = f.read()
    assert old in text
    with open(path, "w") as f:
        f.write(text.replace(old, new))


def test_paper_and_python_records():
    sph = get_example("spherical-pendulum")
    assert system_record(sph)["kind"] == "paper" and system_from_record(system_record(sph)) is sph
    mine = make_example("my-pendulum", lambda nom, act: sph.problem(actual=act, nominal=nom),
                        dict(sph.nominal_params), gains={"matrix-smc": dict(get_example("spherical-pendulum")
                                                                         .gains["matrix-smc"])})
    rec = system_record(mine)
    assert rec["kind"] == "python" and system_key(mine) != system_key(sph)
    with pytest.raises(ConfigError, match="built in Python without a source"):
        system_from_record(rec)


def test_study_file_record_rebuild_and_refusal(study):
    ex = resolve_system(study)
    rec = system_record(ex)
    assert rec["kind"] == "file" and rec["source"] == study and len(rec["sha256"]) == 64
    assert system_from_record(rec) is ex  # same file, same content: the loaded example
    key = system_key(ex)
    _edit(study.replace(".toml", ".xml"), 'mass="1.0"', 'mass="1.1"')  # the model, not the study file
    with pytest.raises(ConfigError, match="has changed since this study ran"):
        system_from_record(rec)
    assert system_key(resolve_system(study)) != key


def test_edited_study_file_gets_a_new_compiled_program(study):
    """The notebook pattern: sweep, edit the study file, sweep again -> a new evaluator (a new
    compile), never the program of the old model; the unedited file reuses its evaluator."""
    kw = dict(draws=4, chunk=4, t1=0.02, dt=1e-4)
    first = sweep_eval.chunk_evaluator(make_setup(study, **kw), 4)
    assert sweep_eval.chunk_evaluator(make_setup(study, **kw), 4) is first
    _edit(study, '"mass:forearm" = 0.96', '"mass:forearm" = 1.01')
    second = sweep_eval.chunk_evaluator(make_setup(study, **kw), 4)
    assert second is not first and not second.compiled
    assert second.program_key is not None and second.program_key != first.program_key


def test_setup_from_config_rebuilds_a_study_file_from_its_source(study):
    setup = make_setup(study, draws=3, chunk=3, t1=0.02, dt=1e-4)
    config = json.loads(json.dumps(setup.config))
    assert config["system"] == "two-link-arm" and config["system_source"]["source"] == study
    assert setup_from_config(config).config_sha256 == setup.config_sha256
    _edit(study, "period = 2.0", "period = 2.5")
    with pytest.raises(ConfigError, match="has changed since this study ran"):
        setup_from_config(config)


def test_training_defaults_are_the_library_s():
    sph = get_example("spherical-pendulum")
    assert training_defaults(sph, "diag-smc") == {"t1": 1.0, "dt": 2e-4, "max_s_gain": 5e4}
    assert "max_s_gain" not in training_defaults(sph, "pid")


def test_tune_from_python_and_cli_train_identically(tmp_path):
    """``smcjax tune`` and ``tune()`` with the same options: the same set-up, engine and loss curve."""
    args = ["spherical-pendulum", "--draws", "2", "--steps", "1", "--t1", "0.01", "--heldout-draws", "2",
            "--heldout-t1", "0.01", "--out", str(tmp_path / "t")]
    assert cli.main(["tune", *args]) == 0
    with open(tmp_path / "t" / "tuning.json") as f:
        rep = json.load(f)
    res = tune("spherical-pendulum", draws=2, steps=1, t1=0.01)
    for k in ("t1", "dt", "rtol", "atol", "solver", "max_s_gain", "engine", "spread", "system_source"):
        assert rep["training"][k] == json.loads(json.dumps(res.settings[k])), k
    assert [h["loss"] for h in rep["loss_curve"]] == [h["loss"] for h in res.history]


@pytest.mark.slow
def test_study_file_sweep_sharded_in_two_processes_then_merged_equals_one(tmp_path):
    """The shipped study file: shards 0/2 and 1/2 as two processes, ``smcjax merge`` in a third,
    bitwise equal to one process (measured: see the issue-19 note)."""
    args = [STUDY, "--draws", "6", "--chunk", "2", "--t1", "0.02", "--dt", "1e-4", "--seed", "3",
            "--no-progress", "--cpu-devices", "1"]
    single, sharded = str(tmp_path / "single"), str(tmp_path / "sharded")
    finish(smcjax_process("sweep", *args, "--out", single))
    procs = [smcjax_process("sweep", *args, "--out", sharded, "--shard", f"{k}/2") for k in range(2)]
    [finish(p) for p in procs]
    finish(smcjax_process("merge", sharded))
    a, b = load_results(single), load_results(sharded)
    for k in a.arrays:
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)
    assert a.metadata["config"] == b.metadata["config"]
    assert a.metadata["config"]["system_source"]["kind"] == "file"


@pytest.mark.slow
def test_robust_tune_of_a_study_file(tmp_path):
    """``tune`` of a study file with ``robust="worst-case"`` draws from the file's own [spread]."""
    res = tune(STUDY, draws=2, steps=1, t1=0.02, dt=1e-4, robust="worst-case", inner_steps=1, inner_starts=2)
    assert res.settings["spread"] == resolve_system(STUDY).default_spread
    assert res.robust["box"]["searched"] and len(res.history) == 2
