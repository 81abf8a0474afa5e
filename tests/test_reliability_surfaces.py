"""Issue 22: the user-facing surfaces (study files, MJCF actuation, tune/worst-case/sweep options, output paths,
interrupted runs, exit statuses), each item with a test, plus property-based suites.

The contract, for every case: exit 2 with a one-line message naming the option or the study-file key (file, table,
key) and what is allowed; or a correct run; never a traceback, never exit 0 with a rewritten value.  Almost every
test here stops before anything is compiled: the command's compute entry point is replaced by a function that
records its arguments (``_Started``), and study files are refused before their MJCF model is loaded.
"""

from __future__ import annotations

import errno
import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from smcjax.cli import main
from smcjax.cli.options import check_output_dir, check_output_file
from smcjax.errors import ConfigError
from smcjax.systems import loader
from smcjax.systems.loader import resolve_system
from smcjax.systems.study_schema import check_corners

HAVE_MJX = importlib.util.find_spec("mujoco") is not None and importlib.util.find_spec("mujoco.mjx") is not None
needs_mjx = pytest.mark.skipif(not HAVE_MJX, reason="the [mjx] extra (mujoco, mujoco-mjx) is not installed")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM_XML = os.path.join(ROOT, "smcjax", "systems", "models", "two_link_arm.xml")
BASE = textwrap.dedent(f"""\
    name = "rel-arm"
    [system]
    mjcf = "{ARM_XML}"
    [initial]
    q0 = [-0.3, 1.2]
    [task]
    point = "hand"
    radius = 0.1
    period = 2.0
    [actual]
    "mass:upper_arm" = 1.2
    "mass:forearm" = 0.96
    [spread]
    "mass:*" = 0.2
    [simulation]
    t1 = 1.0
    rtol = 1e-6
    atol = 1e-9
""")
SPH_TINY = ["--t1", "1e-3", "--dt", "1e-4"]


class _Started(Exception):
    """The command reached its compute entry point (the arguments are in ``args``/``kwargs``)."""

    def __init__(self, *args, **kwargs):
        super().__init__("started")
        self.args_, self.kwargs = args, kwargs


def _start(*args, **kwargs):
    raise _Started(*args, **kwargs)


def _run(argv, capsys):
    """``main(argv)`` -> (exit status, stdout, stderr); a ``_Started`` propagates."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    return int(rc), out.out, out.err


def _message(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


@pytest.fixture
def no_model_load(monkeypatch):
    """A study file must be refused before its model is loaded: loading it fails the test."""
    def _loaded(*args, **kwargs):
        raise AssertionError("the MJCF model was loaded although the study file should have been refused")

    monkeypatch.setattr(loader, "mjcf_example", _loaded)


def _study(tmp_path, text: str, name: str = "study.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# ---------------------------------------------------------------- items 1 and 4: study files, one validation layer

STUDY_CASES = [
    ("actual-negative-mass", ('"mass:forearm" = 0.96', '"mass:forearm" = -0.001'),
     '[actual] "mass:forearm": must be > 0'),
    ("actual-zero-mass", ('"mass:forearm" = 0.96', '"mass:forearm" = 0'), '[actual] "mass:forearm": must be > 0'),
    ("nominal-zero-mass", ("[actual]", '[nominal]\n"mass:forearm" = 0.0\n[actual]'),
     '[nominal] "mass:forearm": must be > 0'),
    ("negative-spread", ('"mass:*" = 0.2', '"mass:*" = -0.5'), '[spread] "mass:*": must lie in [0, 1)'),
    ("spread-1.5", ('"mass:*" = 0.2', '"mass:*" = 1.5'), '[spread] "mass:*": must lie in [0, 1)'),
    ("t1-string", ("t1 = 1.0", 't1 = "abc"'), "[simulation] t1: must be a finite number > 0, got 'abc' (str)"),
    ("t1-zero", ("t1 = 1.0", "t1 = 0"), "[simulation] t1: must be a finite number > 0, got 0"),
    ("t1-negative", ("t1 = 1.0", "t1 = -1"), "[simulation] t1: must be a finite number > 0, got -1"),
    ("t1-nan", ("t1 = 1.0", "t1 = nan"), "[simulation] t1: must be a finite number > 0, got nan"),
    ("rtol-zero", ("rtol = 1e-6", "rtol = 0"), "[simulation] rtol: must be a finite number > 0"),
    ("dt-zero", ("rtol = 1e-6\natol = 1e-9", "dt = 0"), "[simulation] dt: must be a finite number > 0"),
    ("dt-string", ("rtol = 1e-6\natol = 1e-9", 'dt = "fast"'), "[simulation] dt: must be a finite number > 0"),
    ("q0-string", ("q0 = [-0.3, 1.2]", 'q0 = "up"'), "[initial] q0: must be a list of numbers"),
    ("radius-string", ("radius = 0.1", 'radius = "big"'), "[task] radius: must be a finite number > 0"),
    ("period-string", ("period = 2.0", 'period = "x"'), "[task] period: must be a number or a list of numbers"),
    ("gain-string", ("[simulation]", '[controller.gains.matrix-smc]\nb = "x"\n[simulation]'),
     "[controller.gains.matrix-smc] b: must be a number"),
    ("unknown-table", ("[simulation]", "[bogus]\nx = 1\n[simulation]"), ": unknown key(s) bogus; allowed: name"),
    ("unknown-key", ("t1 = 1.0", "t1 = 1.0\nsteps = 3"), "[simulation]: unknown key(s) steps; allowed: t1, dt, rtol"),
    ("actuation-value", ('[initial]', 'actuation = "some"\n[initial]'),
     "[system] actuation: must be one of model, all"),
    ("no-mjcf", (f'mjcf = "{ARM_XML}"\n', ""), "[system] needs mjcf"),
    ("bool-as-number", ("radius = 0.1", "radius = true"), "[task] radius: must be a finite number > 0, got True"),
]


@pytest.mark.parametrize("case, edit, message", STUDY_CASES, ids=[c[0] for c in STUDY_CASES])
def test_study_file_values_are_refused_naming_file_table_and_key(case, edit, message, tmp_path, capsys,
                                                                 no_model_load):
    """Every bad value exits 2 from ``run`` (which validates [spread] like sweep), naming file, table and key, before
    the model is loaded; never ``--t1``/``--spread`` (options the user did not type)."""
    assert edit[0] in BASE
    path = _study(tmp_path, BASE.replace(edit[0], edit[1], 1))
    rc, _, err = _run(["run", path], capsys)
    msg = _message(err)
    assert rc == 2 and f"study file {path}" in msg and message in msg, msg
    assert "--t1" not in msg and "--spread" not in msg and "Traceback" not in err


def test_binary_and_syntax_errors_of_a_study_file(tmp_path, no_model_load):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ConfigError, match="binary.toml: cannot read it as TOML"):
        resolve_system(str(binary))


def test_a_spread_corner_that_is_not_physical_is_named():
    with pytest.raises(ConfigError, match=r'\[spread\] "mass:a": must lie in \[0, 1\)'):
        check_corners("study file s.toml", {"mass:a": 1.0}, {"mass:a": -0.5})
    with pytest.raises(ConfigError, match=r"\[spread\] \"damping:j\" = 0.5: the box's lower end damping:j = -0.5 "
                                          r"\(nominal -1\) is not >= 0"):
        check_corners("study file s.toml", {"damping:j": -1.0}, {"damping:j": 0.5})
    check_corners("x", {"mass:a": 1.0, "gravity": 9.81}, {"mass:a": 0.9, "gravity": 0.5})


@needs_mjx
def test_pattern_values_are_checked_after_expansion_and_actual_masses_through_the_cli(tmp_path, capsys):
    """``[actual] "*" = -1`` (a pattern whose kind is open) is refused once the names are known; ``--actual`` of an
    MJCF robot is refused by MjcfSystem.with_parameters (inertia is scaled with the mass)."""
    path = _study(tmp_path, BASE.replace('"mass:upper_arm" = 1.2\n"mass:forearm" = 0.96', '"*" = -1.0'))
    with pytest.raises(ConfigError, match=r'\[actual\] "mass:upper_arm": must be > 0 .*got -1.0'):
        resolve_system(path)
    ok = _study(tmp_path, BASE, "ok.toml")
    ex = resolve_system(ok)
    with pytest.raises(ConfigError, match="'mass:forearm' = .*out of range; allowed: > 0"):
        ex.problem(actual={"mass:forearm": -0.001})
    with pytest.raises(ConfigError, match="'damping:elbow' = .*out of range; allowed: >= 0"):
        ex.problem(actual={"damping:elbow": -1.0})


# ---------------------------------------------------------------- module:attr systems that fail

@pytest.mark.parametrize("source, message", [
    ("raise RuntimeError('boom at import')\n", "importing '{m}' failed \\(RuntimeError: boom at import\\)"),
    ("def example(:\n", "importing '{m}' failed \\(SyntaxError"),
    ("def example(x):\n    return x\n", "calling example\\(\\) failed \\(TypeError: .*must take no arguments"),
    ("def example():\n    raise ValueError('bad')\n", "calling example\\(\\) failed \\(ValueError: bad\\)"),
], ids=["raises", "syntax-error", "needs-arguments", "call-raises"])
def test_module_attribute_that_fails_is_one_message(source, message, tmp_path, monkeypatch, capsys):
    name = f"relmod_{abs(hash((source, str(tmp_path)))) % 10**8}"
    (tmp_path / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    rc, _, err = _run(["run", f"{name}:example"], capsys)
    assert rc == 2 and "Traceback" not in err
    assert __import__("re").search(message.format(m=name), _message(err)), _message(err)


# ---------------------------------------------------------------- item 2: MJCF without <actuator>

@needs_mjx
def test_a_model_without_actuators_is_refused_naming_the_study_file_key(tmp_path, capsys):
    import re

    xml = tmp_path / "noact.xml"
    xml.write_text(re.sub(r"<actuator>.*?</actuator>", "", open(ARM_XML).read(), flags=re.S))
    path = _study(tmp_path, BASE.replace(ARM_XML, str(xml)))
    rc, _, err = _run(["run", path], capsys)
    msg = _message(err)
    assert rc == 2 and "the model has no <actuator>, so no joint is driven" in msg
    assert 'actuation = "all" in the study file\'s [system] table' in msg
    ok = _study(tmp_path, BASE.replace(f'mjcf = "{ARM_XML}"', f'mjcf = "{xml}"\nactuation = "all"'), "all.toml")
    assert resolve_system(ok).coordinates == ("shoulder", "elbow")


# ---------------------------------------------------------------- items 3 and 8: options, never rewritten

@pytest.mark.parametrize("argv, message", [
    (["tune", "spherical-pendulum", "--loss", "ise=1", "--loss", "ise=5"], "--loss ise is given twice"),
    (["tune", "spherical-pendulum", "--loss", "ise,ise"], "--loss ise is given twice"),
    (["tune", "spherical-pendulum", "--loss", "ise=-1"], "--loss ise: the weight must be a finite number >= 0"),
    (["tune", "spherical-pendulum", "--tune", "b,b"], "--tune: b given twice"),
    (["tune", "spherical-pendulum", "--tune", ","], "--tune: give at least one gain name"),
    (["tune", "spherical-pendulum", "--heldout-draws", "0"], "--heldout-draws must be an integer >= 1, got 0"),
    (["tune", "spherical-pendulum", "--draws", "-1"], "--draws must be an integer >= 1, got -1"),
    (["tune", "spherical-pendulum", "--steps", "-1"], "--steps must be an integer >= 0, got -1"),
    (["tune", "spherical-pendulum", "--lr", "-0.1"], "--lr must be a finite number > 0"),
    (["tune", "spherical-pendulum", "--gain", "b=1", "--gain", "b=2"], "--gain b is given twice"),
    (["worst-case", "spherical-pendulum", "--metric", "max_abs_error", "--sweep-starts", "10", "--starts", "2"],
     "--sweep-starts must be an integer in [0, min(--starts, --draws)] = [0, 2], got 10"),
    (["worst-case", "spherical-pendulum", "--metric", "max_abs_error", "--starts", "0"], "--starts must be"),
    (["worst-case", "spherical-pendulum", "--metric", "max_abs_error", "--steps", "-2"], "--steps must be"),
    (["worst-case", "spherical-pendulum", "--metric", "max_abs_error", "--spread", "m=0.1", "--spread", "m=0.2"],
     "--spread m is given twice"),
    (["sweep", "spherical-pendulum", "--draws", "4", "--trajectories", "-1", *SPH_TINY],
     "--trajectories must be an integer in [0, --draws 4]"),
    (["sweep", "spherical-pendulum", "--draws", "4", "--trajectories", "5", *SPH_TINY],
     "--trajectories must be an integer in [0, --draws 4]"),
    (["sweep", "spherical-pendulum", "--draws", "4", "--shard", "-1/2", *SPH_TINY],
     "--shard must be K/N with integers 0 <= K < N"),
    (["sweep", "spherical-pendulum", "--draws", "4", "--scheduler", "notanaddress", *SPH_TINY],
     "--scheduler notanaddress: not a scheduler address"),
    (["run", "spherical-pendulum", "--t1", "1e-3", "--dt", "-1e-4"], "--dt must be finite and > 0, got -0.0001"),
    (["run", "spherical-pendulum", *SPH_TINY, "--gain", "b=1e308"],
     "the step-stability guard cannot assess --dt: the closed loop's linearisation at q0 is not finite"),
], ids=lambda v: v if isinstance(v, str) else None)
def test_options_are_refused_naming_the_option(argv, message, capsys, monkeypatch, tmp_path):
    for target in ("smcjax.cli.tune.tune_and_evaluate", "smcjax.cli.worst_case.worst_case",
                   "smcjax.cli.sweep.run_sweep", "smcjax.cli.run.simulate"):
        monkeypatch.setattr(target, _start)
    if argv[0] in ("tune", "worst-case", "sweep"):
        argv = [*argv, "--out", str(tmp_path / "out")]
    rc, _, err = _run(argv, capsys)
    assert rc == 2 and message in _message(err) and "Traceback" not in err, err


def test_negative_values_reach_the_range_checks():
    from smcjax.cli import build_parser

    p = build_parser()
    assert p.parse_args(["run", "x", "--dt", "-1e-4"]).dt == -1e-4
    assert p.parse_args(["sweep", "x", "--draws", "1", "--shard", "-1/2"]).shard == "-1/2"
    assert p.parse_args(["run", "x", "--t1", "-inf"]).t1 == float("-inf")
    assert p.parse_args(["tune", "x", "--heldout-draws", "-3"]).heldout_draws == -3


def test_tune_hands_every_option_over_unchanged(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr("smcjax.cli.tune.tune_and_evaluate", _start)
    with pytest.raises(_Started) as started:
        main(["tune", "spherical-pendulum", "--steps", "0", "--tune", "b,k", "--loss", "ise=2,effort=0.5",
              "--heldout-draws", "3", "--draws", "2", "--out", str(tmp_path / "t")])
    kw = started.value.kwargs
    assert kw["steps"] == 0 and kw["tuned"] == ("b", "k") and kw["heldout_draws"] == 3 and kw["draws"] == 2
    assert dict(kw["loss"].weights) == {"ise": 2.0, "effort": 0.5}
    assert kw["overlap"] is True
    with pytest.raises(_Started) as started:
        main(["tune", "spherical-pendulum", "--steps", "0", "--no-overlap", "--out", str(tmp_path / "u")])
    assert started.value.kwargs["overlap"] is False


def test_heldout_initial_row_is_the_training_start(monkeypatch, tmp_path):
    """tune moves η = 0 to 1e-3 (softplus > 0): the held-out "initial" row, tuning.json's initial_gains and
    steps=0's tuned gains are then all that start, and the move is announced and recorded."""
    from smcjax.studies.tune import evaluation

    start = {"b": 10.0, "k": 5.0, "eps": 1e-3, "eta": 1e-3, "gamma": 2.0, "mu_min": 0.1, "mu_max": 0.3}

    class Res:
        initial_gains, gains, tuned, history, scales, robust = dict(start), dict(start), ("eta",), [], {}, None
        seconds_per_step = compile_seconds = peak_rss_mb = xla_temp_mb = 0.0
        settings = {"engine": {"options": {}}, "loss": {"weights": {"ise": 1.0}},
                    "given_gains": {**start, "eta": 0.0}, "moved_initial_gains": {"eta": [0.0, 1e-3]}}

    seen = {}

    def heldout(ex, name, candidates, *args, ran=None):
        seen.update(candidates)
        raise _Started

    monkeypatch.setattr(evaluation, "tune", lambda *a, **k: Res())
    monkeypatch.setattr(evaluation, "_evaluate_heldout", heldout)
    with pytest.raises(_Started):
        evaluation.tune_and_evaluate("spherical-pendulum", out=str(tmp_path / "t"), heldout_draws=2, log=None)
    assert seen["initial"] == start == seen["tuned"]
    from smcjax.studies.tune.training import _moved_gains

    assert _moved_gains({"eta": 0.0, "b": 10.0}, {"eta": 1e-3, "b": 10.000000000000002}, ("eta", "b")) == {
        "eta": (0.0, 1e-3)}


@pytest.mark.slow
def test_tune_with_zero_steps_returns_the_initial_gains(tmp_path):
    from smcjax.studies.tune import tune
    from smcjax.systems import get_example

    paper = get_example("spherical-pendulum").gains["diag-smc"]
    res = tune("spherical-pendulum", "diag-smc", draws=1, steps=0, t1=0.01, dt=1e-4, log=None)
    assert res.gains == res.initial_gains == {**paper, "eta": res.initial_gains["eta"]}  # bitwise, but eta
    assert res.settings["moved_initial_gains"] == {"eta": [0.0, pytest.approx(1e-3)]}


# ---------------------------------------------------------------- item 5: merge of a corrupt shard record

def test_a_corrupt_shard_record_is_named(tmp_path):
    from smcjax.studies.sweep.store import SHARD_DIR, SweepStore

    (tmp_path / SHARD_DIR).mkdir()
    bad = tmp_path / SHARD_DIR / "shard_0_of_2.json"
    bad.write_text('{"config_sha256": "ab')
    with pytest.raises(ConfigError, match=f"merge: cannot read the shard record {bad}"):
        SweepStore(str(tmp_path), "ab", resume=False).shard_records()


# ---------------------------------------------------------------- item 6: write probes

def test_output_paths_are_probed_by_writing(tmp_path, capsys, monkeypatch):
    for path in ("/proc/smcjax-probe/o.json", "/proc/o.json"):
        with pytest.raises(ConfigError, match="--json"):
            check_output_file(path, "--json")
    with pytest.raises(ConfigError, match="--out /proc/smcjax-probe"):
        check_output_dir("/proc/smcjax-probe", "--out")
    deep = tmp_path / "a" / "b" / "o.json"
    check_output_file(str(deep), "--json")
    check_output_dir(str(tmp_path / "c" / "d"), "--out")
    assert sorted(os.listdir(tmp_path)) == []  # the probes leave nothing behind
    existing = tmp_path / "e.json"
    existing.write_text("keep")
    check_output_file(str(existing), "--json")
    assert existing.read_text() == "keep"
    monkeypatch.setattr("smcjax.cli.run.simulate", _start)
    rc, _, err = _run(["run", "spherical-pendulum", *SPH_TINY, "--json", "/proc/o.json"], capsys)
    assert rc == 2 and "--json /proc/o.json: cannot create the file" in _message(err)


# ---------------------------------------------------------------- item 7: interrupted, full disk, exit statuses

@pytest.mark.parametrize("error, status, words", [
    (KeyboardInterrupt(), 130, "interrupted (Ctrl-C); the chunks already written in"),
    (OSError(errno.ENOSPC, "No space left on device", "chunk_000001.npz"), 1,
     "error: no space left on the device writing chunk_000001.npz"),
])
def test_interrupted_or_full_disk_sweep_is_one_line_with_the_resume_command(error, status, words, tmp_path, capsys,
                                                                           monkeypatch):
    out = tmp_path / "sw"

    def fail(*args, **kwargs):
        out.mkdir(exist_ok=True)
        raise error

    monkeypatch.setattr("smcjax.cli.sweep.run_sweep", fail)
    argv = ["sweep", "spherical-pendulum", "--draws", "4", *SPH_TINY, "--out", str(out)]
    rc, _, err = _run(argv, capsys)
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == status and len(lines) == 1 and words in lines[0] and "Traceback" not in err
    assert lines[0].endswith(f"smcjax sweep spherical-pendulum --draws 4 --t1 1e-3 --dt 1e-4 --out {out} --resume"
                             + (" once there is room" if status == 1 else ""))


def test_a_sweep_whose_every_draw_diverged_exits_1(tmp_path, capsys, monkeypatch):
    class R:
        summary = {"draws": 4, "diverged_draws": 4}

    monkeypatch.setattr("smcjax.cli.sweep.run_sweep", lambda *a, **k: R())
    monkeypatch.setattr("smcjax.cli.sweep.print_summary", lambda *a, **k: None)
    rc, _, err = _run(["sweep", "spherical-pendulum", "--draws", "4", *SPH_TINY, "--out", str(tmp_path / "s")], capsys)
    assert rc == 1 and "every one of the 4 draws diverged" in err
    R.summary = {"draws": 4, "diverged_draws": 3}
    rc, _, _ = _run(["sweep", "spherical-pendulum", "--draws", "4", *SPH_TINY, "--out", str(tmp_path / "s2")], capsys)
    assert rc == 0


def test_worst_case_refuses_an_out_holding_a_result(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("smcjax.cli.worst_case.worst_case", _start)
    (tmp_path / "worst_case.json").write_text(json.dumps({}))
    rc, _, err = _run(["worst-case", "spherical-pendulum", "--metric", "max_abs_error", *SPH_TINY,
                       "--out", str(tmp_path)], capsys)
    assert rc == 2 and "already holds a worst-case result (worst_case.json)" in _message(err)


# ---------------------------------------------------------------- item 9: no Warp probe lines

@needs_mjx
def test_importing_mujoco_prints_no_warp_probe_lines():
    code = "from smcjax.systems.mjcf import import_mujoco; import_mujoco(); print('done')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "done", (r.stdout, r.stderr)
    assert "Failed to import" not in r.stdout + r.stderr


# ---------------------------------------------------------------- item 11: property-based suites

_HOSTILE = ["abc", "", 0, -1, -0.5, 1e-300, 1e300, float("nan"), float("inf"), True, [1, 2], {"a": 1}, 0.5, 2.0, 3]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(v), repr(v))
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


#: (table, key as written, oracle: is the value valid?) of the study-file values the property test varies
_KEYS = [
    ("simulation", "t1", lambda v: _num(v) and v > 0), ("simulation", "rtol", lambda v: _num(v) and v > 0),
    ("task", "radius", lambda v: _num(v) and v > 0), ("task", "period", lambda v: _num(v) and v > 0),
    ("spread", '"mass:*"', lambda v: _num(v) and 0 <= v < 1),
    ("actual", '"mass:forearm"', lambda v: _num(v) and v > 0),
    ("initial", "q0", lambda v: isinstance(v, list) and all(_num(x) for x in v)),
]


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) != float("inf")


@st.composite
def _study_variant(draw):
    """The base study with one value replaced, one unknown key added, or one table removed."""
    kind = draw(st.sampled_from(["value", "value", "value", "extra", "missing"]))
    text = BASE
    if kind == "value":
        table, key, ok = draw(st.sampled_from(_KEYS))
        value = draw(st.one_of(st.sampled_from(_HOSTILE), st.floats(allow_nan=True, allow_infinity=True),
                               st.integers(-5, 5)))
        lines = text.splitlines()
        at = next(i for i, line in enumerate(lines) if line.startswith(f"{key} = ")
                  and _table_of(lines, i) == table)
        lines[at] = f"{key} = {_toml_value(value)}"
        return "\n".join(lines) + "\n", (table, key.strip('"'), ok(value))
    if kind == "extra":
        table = draw(st.sampled_from(["system", "task", "simulation", "initial"]))
        key = draw(st.sampled_from(["colour", "steps", "t2", "q1"]))
        return text.replace(f"[{table}]\n", f"[{table}]\n{key} = 1\n", 1), (table, key, False)
    return text.replace(f'mjcf = "{ARM_XML}"\n', ""), ("system", "mjcf", False)


def _table_of(lines, i) -> str:
    for line in reversed(lines[:i]):
        if line.startswith("["):
            return line.strip("[]")
    return ""


def test_property_study_files(tmp_path, monkeypatch):
    """Random study files: refused (ConfigError) naming the file, the table and the key, or accepted by the
    validation layer only with a valid value (the model load is replaced by a stand-in)."""
    class _Loaded(Exception):
        pass

    def loaded(*args, **kwargs):
        raise _Loaded

    monkeypatch.setattr(loader, "mjcf_example", loaded)
    outcomes = {"refused": 0, "accepted": 0}

    @settings(max_examples=80, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(_study_variant())
    def check(variant):
        text, (table, key, valid) = variant
        path = tmp_path / "p.toml"
        path.write_text(text)
        try:
            loader.load_study(str(path))
        except _Loaded:
            assert valid, f"accepted an invalid [{table}] {key}: {text}"
            outcomes["accepted"] += 1
        except ConfigError as err:
            msg = str(err)
            assert not valid or "rtol and atol" in msg, f"refused a valid value: {msg}"
            assert msg.startswith(f"study file {path}") and f"[{table}]" in msg and key in msg, msg
            outcomes["refused"] += 1

    check()
    assert outcomes["refused"] and outcomes["accepted"], outcomes


@st.composite
def _mjcf_variant(draw):
    """A chain of 1-3 hinges; each joint with or without a motor; optionally joints/actuation options."""
    n = draw(st.integers(1, 3))
    motors = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    body = ""
    for k in reversed(range(n)):
        body = (f'<body name="l{k}" pos="{0.3 if k else 0} 0 0"><joint name="j{k}" axis="0 1 0"/>'
                '<geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="1" contype="0" conaffinity="0"/>'
                f"{body}</body>")
    acts = "".join(f'<motor joint="j{k}"/>' for k in range(n) if motors[k])
    xml = (f'<mujoco><compiler angle="radian"/><worldbody>{body}</worldbody>'
           + (f"<actuator>{acts}</actuator>" if acts else "") + "</mujoco>")
    options = {}
    if draw(st.booleans()):
        options["actuation"] = draw(st.sampled_from(["model", "all"]))
    if draw(st.booleans()):
        options["joints"] = [f"j{k}" for k in range(n)]
    return xml, motors, options


@needs_mjx
@settings(max_examples=12, deadline=None, derandomize=True, database=None)
@given(_mjcf_variant())
def test_property_mjcf_actuation(variant):
    """MJCF variants: refused naming actuation = "all" (no <actuator>) or the undriven joints, or loaded with every
    joint driven (never an undriven joint taken silently as an ideal motor)."""
    from smcjax.systems.mjcf import MjcfSystem

    xml, motors, options = variant
    every = options.get("actuation") == "all"
    try:
        s = MjcfSystem.from_xml_string(xml, **options)
    except ConfigError as err:
        msg = str(err)
        assert not every, msg
        if not any(motors):
            assert "has no <actuator>" in msg and 'actuation = "all"' in msg
        else:
            undriven = [f"j{k}" for k, m in enumerate(motors) if not m]
            assert undriven and "have no joint actuator" in msg and 'actuation = "all"' in msg, msg
        return
    assert every or all(motors), (xml, options)
    assert len(s.joint_names) == len(motors)


def _int_text():
    return st.one_of(st.integers(-3, 12).map(str), st.sampled_from(["-1", "0", "1", "2", "3", "10"]))


@st.composite
def _search_argv(draw, out: str):
    """tune or worst-case with random counts, loss/tune lists (duplicates included), learning rates."""
    if draw(st.booleans()):
        argv = ["tune", "spherical-pendulum", "--out", out]
        opts = {"--draws": _int_text(), "--steps": _int_text(), "--heldout-draws": _int_text(),
                "--lr": st.sampled_from(["0.1", "-0.1", "0", "nan", "1e-3"]),
                "--cvar-alpha": st.sampled_from(["0.5", "1", "-0.1", "0"]),
                "--loss": st.lists(st.sampled_from(["ise", "effort=0.1", "max_error=2", "ise=3"]), min_size=1,
                                   max_size=3).map(",".join),
                "--tune": st.lists(st.sampled_from(["b", "k", "eps"]), min_size=1, max_size=3).map(",".join)}
    else:
        argv = ["worst-case", "spherical-pendulum", "--metric", "max_abs_error", *SPH_TINY, "--out", out]
        opts = {"--starts": _int_text(), "--sweep-starts": _int_text(), "--steps": _int_text(),
                "--draws": _int_text(), "--lr": st.sampled_from(["0.3", "-1", "0", "inf"]),
                "--traj-points": st.sampled_from(["1", "2", "401"])}
    chosen = draw(st.lists(st.sampled_from(sorted(opts)), unique=True, min_size=1, max_size=4))
    for option in chosen:
        argv += [option, draw(opts[option])]
    return argv


def _given(argv) -> dict:
    return {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--")}


def _tune_ok(o: dict) -> bool:
    def n(key, default):
        return float(o.get(key, default))

    loss = o.get("--loss", "ise").split(",")
    names = [part.partition("=")[0] for part in loss]
    tuned = o.get("--tune", "b").split(",")
    return (n("--draws", 8) >= 1 and n("--steps", 30) >= 0 and n("--heldout-draws", 16) >= 1
            and n("--lr", 0.1) > 0 and n("--lr", 0.1) == n("--lr", 0.1) and 0 <= n("--cvar-alpha", 0.75) < 1
            and len(set(names)) == len(names) and len(set(tuned)) == len(tuned))


def _worst_ok(o: dict) -> bool:
    starts, draws = int(o.get("--starts", 8)), int(o.get("--draws", 64))
    lr = float(o.get("--lr", 0.3))
    ks = int(o.get("--sweep-starts", 0))
    return (starts >= 1 and draws >= 1 and int(o.get("--steps", 10)) >= 0 and int(o.get("--traj-points", 401)) >= 2
            and 0 < lr < float("inf") and 0 <= ks <= min(starts, draws))


def test_property_tune_and_worst_case_options(tmp_path, capsys, monkeypatch):
    """Random tune / worst-case options: exit 2 naming one of the options given, or the compute entry point is
    reached with every value exactly as given (no clipping: starts, sweep_starts, steps, tuned, loss weights)."""
    monkeypatch.setattr("smcjax.cli.tune.tune_and_evaluate", _start)
    monkeypatch.setattr("smcjax.cli.worst_case.worst_case", _start)
    out = str(tmp_path / "o")
    tally = {"refused": 0, "started": 0}

    @settings(max_examples=60, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(_search_argv(out))
    def check(argv):
        given_ = _given(argv)
        ok = _tune_ok(given_) if argv[0] == "tune" else _worst_ok(given_)
        try:
            rc, _, err = _run(argv, capsys)
        except _Started as started:
            capsys.readouterr()
            assert ok, f"started with an invalid option: {argv}"
            kw = started.kwargs
            if argv[0] == "tune":
                assert kw["steps"] == int(given_.get("--steps", 30)) and kw["draws"] == int(given_.get("--draws", 8))
                assert kw["heldout_draws"] == int(given_.get("--heldout-draws", 16))
                if "--tune" in given_:
                    assert kw["tuned"] == tuple(given_["--tune"].split(","))
            else:
                # left out: None, the default (8, or fewer when a --budget cannot hold them: plan_search)
                assert kw["starts"] == (int(given_["--starts"]) if "--starts" in given_ else None)
                assert kw["sweep_draws"] == (int(given_["--draws"]) if "--draws" in given_ else None)
                assert kw["steps"] == int(given_.get("--steps", 10))
                if "--sweep-starts" in given_:
                    assert kw["sweep_starts"] == int(given_["--sweep-starts"])
            tally["started"] += 1
            return
        msg = _message(err)
        assert rc == 2 and "Traceback" not in err, (argv, err)
        assert not ok, f"refused valid options {argv}: {msg}"
        assert any(option in msg for option in given_), (argv, msg)
        tally["refused"] += 1

    check()
    assert tally["refused"] and tally["started"], tally
