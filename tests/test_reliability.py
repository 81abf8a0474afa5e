"""Issue 12 (reliability), items 2, 4 and 6 for ``smcjax run`` and the library, plus a property-based
test that feeds random finite / non-finite / negative / malformed values to every ``run`` option and gain.

The contract: ``smcjax run`` exits 0 with finite metrics and ``"diverged": false``, or 1 with the run
flagged diverged and the reason printed, or 2 with a one-line message naming an option; never a
traceback, never a NaN called success.  Every CLI run here uses t1 = 1e-3 s (10 steps) or the issue's
one-step ``--dt 20`` example, so that the few compiled set-ups are shared by all tests in this file.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import shutil
import tempfile

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import smcjax as s
from smcjax.cli import main
from smcjax.closedloop.divergence import (
    DIVERGED_STATUS,
    DIVERGENCE_REASONS,
    ERROR_BOUND_FACTOR,
    check_divergence,
    error_bound,
)
from smcjax.closedloop.simulate import STATUS_NAMES
from smcjax.control.controllers import CONTROLLERS, controller_gain_keys
from smcjax.errors import ConfigError
from smcjax.systems import PAPER_EXAMPLES

SPH = s.get_example("spherical-pendulum")
TRI = s.get_example("triple-pendulum")
TINY = ["--t1", "1e-3", "--dt", "1e-4"]  # 10 fixed steps


def _run(argv, capsys) -> tuple[int, str, str]:
    """``smcjax.cli.main(argv)`` -> (exit status, stdout, stderr); SystemExit is an exit status."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out = capsys.readouterr()
    return int(rc), out.out, out.err


def _no_simulation(*args, **kwargs):
    raise AssertionError("the simulation started although the options should have been refused")


class _Started(Exception):
    pass


def _stop_at_simulate(*args, **kwargs):
    raise _Started


# ---------------------------------------------------------------- item 2: physical divergence

def test_status_names_keep_diffrax_indices_and_append_diverged():
    assert STATUS_NAMES[DIVERGED_STATUS] == "diverged" and len(STATUS_NAMES) == DIVERGED_STATUS + 1
    assert STATUS_NAMES.index("max_steps_reached") == 1 and STATUS_NAMES.index("nonfinite") == 9


def test_issue_example_is_reported_diverged(tmp_path, capsys):
    """``--t1 0.05 --dt 20 --force``: max|e| = 1728 m for a 3 m pendulum was exit 0, "diverged": false."""
    out = tmp_path / "o.json"
    rc, stdout, err = _run(["run", "spherical-pendulum", "--t1", "0.05", "--dt", "20", "--force",
                            "--json", str(out)], capsys)
    data = json.loads(out.read_text())
    assert rc == 1 and data["diverged"] is True
    assert data["divergence_reason"] == "error_bound" and data["solver"]["status"] == "diverged"
    assert max(data["max_abs_error"]) > ERROR_BOUND_FACTOR * 3.0  # the bound: 100 rod lengths
    assert "DIVERGED: max|e_i| exceeded 100 x the system size 3 (bound 300)" in err and "status=diverged" in stdout


def _metrics_of(result, **changes):
    m = result.metrics
    for name, value in changes.items():
        m = eqx.tree_at(lambda x, n=name: getattr(x, n), m, value)
    return m


def test_check_divergence_is_pure_jax_under_jit_and_vmap():
    """The four verdicts in one vmapped, jitted call: ok, solver failed, NaN, error beyond the bound."""
    problem = SPH.problem()
    r = s.simulate(problem, s.make_controller("diag-smc", SPH.gains["diag-smc"]), t1=1e-3, dt=1e-4)
    assert r.status_name() == "successful" and r.divergence_reason_name() == "none" and not bool(r.diverged)
    bound = float(error_bound(problem))
    assert bound == ERROR_BOUND_FACTOR * 3.0 == ERROR_BOUND_FACTOR * problem.characteristic_size
    lanes = [_metrics_of(r), _metrics_of(r), _metrics_of(r, control_cost=jnp.array([1.0, jnp.nan, 0.0])),
             _metrics_of(r, max_abs_error=jnp.array([0.0, 1.01 * bound, 0.0]))]
    metrics = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *lanes)
    final = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 4), r.final_state)
    solver_status = jnp.array([0, 1, 0, 0], jnp.int32)
    verdict = jax.jit(jax.vmap(check_divergence, in_axes=(None, 0, 0, 0)))(problem, metrics, final, solver_status)
    assert [DIVERGENCE_REASONS[i] for i in verdict.reason.tolist()] == ["none", "solver", "nonfinite", "error_bound"]
    assert verdict.diverged.tolist() == [False, True, True, True]
    assert [STATUS_NAMES[i] for i in verdict.status.tolist()] == ["successful", "max_steps_reached", "diverged",
                                                                 "diverged"]
    just_inside = check_divergence(problem, _metrics_of(r, max_abs_error=jnp.full(3, 0.99 * bound)),
                                   r.final_state, 0)
    assert not bool(just_inside.diverged)


def test_a_nan_draw_gets_status_diverged_through_simulate():
    """A traced NaN parameter (not validated inside vmap) ends NaN: status "diverged", reason nonfinite."""
    ctrl = s.make_controller("diag-smc", SPH.gains["diag-smc"])
    params = {"m": jnp.array([6.0, 6.0]), "cd": jnp.array([0.47, jnp.nan])}
    r = s.simulate_batch(s.example_builder(SPH), params, ctrl, method="diffrax", t1=1e-3, dt=1e-4)
    assert [STATUS_NAMES[i] for i in r.status.tolist()] == ["successful", "diverged"]
    assert [DIVERGENCE_REASONS[i] for i in r.divergence_reason.tolist()] == ["none", "nonfinite"]


def test_problem_size_defaults_and_validation():
    assert SPH.problem().characteristic_size == 3.0 and TRI.problem().characteristic_size == math.pi
    p = SPH.problem()
    plain = s.TrackingProblem(nominal=p.nominal, actual=p.actual, constraint=p.constraint, q0=p.q0, qd0=p.qd0)
    assert float(plain.characteristic_size) == pytest.approx(3.0 / math.sqrt(2.0))  # max|q0|
    with pytest.raises(ConfigError, match="'size'"):
        s.TrackingProblem(nominal=p.nominal, actual=p.actual, constraint=p.constraint, q0=p.q0, qd0=p.qd0, size=0.0)


# ---------------------------------------------------------------- item 4: bad settings found early

@pytest.mark.parametrize("argv, message", [
    (["--t1", "1e6", "--dt", "1e-6"], "--t1 1e+06 / --dt 1e-06 = 1,000,000,000,000 fixed steps"),
    (["--t1", "1e300", "--dt", "1e-300"], "--t1/--dt = 1e+300/1e-300 = inf fixed steps"),
    (["--t1", "1e-3", "--solver", "kvaerno5"], "solver kvaerno5 is implicit"),
    (["--t1", "inf"], "--t1 must be finite and > 0"),
    (["--t1", "1e-3", "--rtol", "nan", "--atol", "1e-9"], "--rtol must be finite and > 0"),
    (["--t1", "1e-3", "--rtol", "-1", "--atol", "1e-9"], "--rtol must be finite and > 0"),
])
def test_absurd_time_settings_are_refused_before_any_compute(argv, message, capsys, monkeypatch):
    monkeypatch.setattr("smcjax.cli.run.simulate", _no_simulation)
    rc, _, err = _run(["run", "spherical-pendulum", *argv], capsys)
    assert rc == 2 and message in err and "Traceback" not in err


def test_huge_step_count_runs_with_force_after_a_warning(capsys, monkeypatch):
    monkeypatch.setattr("smcjax.cli.run.simulate", _stop_at_simulate)
    with pytest.raises(_Started):
        main(["run", "spherical-pendulum", "--t1", "1e6", "--dt", "1e-6", "--force"])
    err = capsys.readouterr().err
    assert "warning: --t1 1e+06 / --dt 1e-06 = 1,000,000,000,000 fixed steps (estimated" in err
    assert "(--force: running anyway)" in err


def test_long_run_prints_steps_and_estimated_time_first(capsys, monkeypatch):
    monkeypatch.setattr("smcjax.cli.run.simulate", _stop_at_simulate)
    with pytest.raises(_Started):
        main(["run", "spherical-pendulum", "--t1", "100", "--dt", "1e-4"])
    err = capsys.readouterr().err
    assert "note: --t1 100 / --dt 0.0001 = 1,000,000 fixed steps (estimated 24 s per run with dopri5" in err


@pytest.mark.parametrize("system", list(PAPER_EXAMPLES))
def test_every_physical_parameter_must_be_finite(system):
    """``g = nan`` was accepted while ``m = nan`` was refused; now every parameter, actual or nominal."""
    ex = PAPER_EXAMPLES[system]
    cls = type(ex.problem().actual)
    for name in cls.__dataclass_fields__:
        with pytest.raises(ConfigError, match=f"'{name}' must be finite"):
            cls(**{name: float("nan")})
    for key in ex.actual_keys:
        for label in ("actual", "nominal"):
            with pytest.raises(ConfigError, match=f"'{key}' must be finite"):
                ex.problem(**{label: {key: float("inf")}})


def test_reversed_gravity_runs_with_a_warning_naming_eq_21(tmp_path, capsys):
    out = tmp_path / "g.json"
    rc, _, err = _run(["run", "spherical-pendulum", *TINY, "--actual", "g=-9.81", "--json", str(out)], capsys)
    data = json.loads(out.read_text())
    check = data["assumptions"]["uncertainty_bound"]
    assert rc == 0 and not data["diverged"] and check["held"] is False and check["equation"] == "Eq. (21)"
    assert data["max_uncertainty_inf_norm"] >= 2.0
    assert "warning: design assumption Eq. (21) violated: max‖δq̈‖∞ = " in err and ">= Γ = 2" in err


def test_heavy_actual_mass_warns_about_eq_29(tmp_path, capsys):
    out = tmp_path / "m.json"
    rc, _, err = _run(["run", "spherical-pendulum", *TINY, "--actual", "m=20", "--json", str(out)], capsys)
    data = json.loads(out.read_text())
    assert rc == 0 and data["assumptions"]["mass_bounds"]["held"] is False
    assert "design assumption Eqs. (27), (29) violated: 1/μ_i in [0.05, 0.05]" in err


def test_paper_setup_holds_its_assumptions(tmp_path, capsys):
    out = tmp_path / "p.json"
    rc, _, err = _run(["run", "spherical-pendulum", *TINY, "--json", str(out)], capsys)
    data = json.loads(out.read_text())
    assert rc == 0 and all(a["held"] for a in data["assumptions"].values()) and "warning" not in err
    assert set(data["assumptions"]) == {"uncertainty_bound", "mass_bounds"}


# ---------------------------------------------------------------- item 6: the Python API's messages

def test_gain_of_wrong_length_names_the_gain_and_the_shape():
    gains = {**SPH.gains["diag-smc"], "b": jnp.array([10.0, 10.0])}
    with pytest.raises(ConfigError, match=r"DiagonalSMC: 'b' must be a scalar or have shape \(3,\), got shape \(2,\)"):
        s.simulate(SPH.problem(), s.DiagonalSMC(**gains), t1=1e-3, dt=1e-4)


@pytest.mark.parametrize("field", ["q0", "qd0", "qc0", "qcd0"])
def test_nonfinite_initial_state_is_blamed_on_itself(field):
    p = SPH.problem()
    kw = dict(nominal=p.nominal, actual=p.actual, constraint=p.constraint, q0=p.q0, qd0=p.qd0)
    kw[field] = jnp.array([1.0, jnp.nan, 0.0])
    with pytest.raises(ConfigError, match=f"TrackingProblem: '{field}' must be finite"):
        s.TrackingProblem(**kw)


def test_implicit_solver_with_fixed_step_is_a_clear_error():
    ctrl = s.make_controller("pid", SPH.gains["pid"])
    with pytest.raises(ConfigError, match="implicit solver Kvaerno5 with a fixed step needs tolerances"):
        s.simulate(SPH.problem(), ctrl, t1=1e-3, dt=1e-4, solver=diffrax.Kvaerno5())


# ---------------------------------------------------------------- property-based: every option and gain

#: how each property-test example ended: (test, outcome) -> count (printed; see the issue-12 report)
OUTCOMES: collections.Counter = collections.Counter()
#: (exit status, the option named first / the divergence reason) -> count, over both property tests
DETAILS: collections.Counter = collections.Counter()

_HOSTILE = ["0", "-0", "-1", "1e-300", "-1e-300", "1e300", "-1e300", "1e400", "nan", "NaN", "inf", "-inf",
            "abc", "", "0x10", "1,5"]


def _weighted(*branches):
    """``one_of`` with integer weights: ``_weighted((3, a), (1, b))`` draws a three times as often as b."""
    table = [strategy for weight, strategy in branches for _ in range(weight)]
    return st.integers(0, len(table) - 1).flatmap(lambda i: table[i])


def _number_text(typical: float = 1.0):
    """Values as a user would type them: near the typical one (most often), far from it, of the
    other sign, hostile strings, arbitrary floats."""
    def scaled(lo, hi):
        return st.floats(min_value=lo, max_value=hi).map(lambda x: f"{typical * 10.0 ** x:g}")

    near = scaled(-1, 1)
    return _weighted((6, near), (1, scaled(-300, 300)), (1, near.map(lambda v: str(-float(v)))),
                     (1, st.sampled_from(_HOSTILE)), (1, st.floats(allow_nan=True, allow_infinity=True).map(repr)))


@st.composite
def _gain_options(draw, system: str, controller: str) -> list[str]:
    ex = PAPER_EXAMPLES[system]
    paper = ex.gains.get(controller, {})
    keys = list(controller_gain_keys(controller)) + ["lambda", "B"]  # two keys no controller has
    chosen = draw(st.lists(st.sampled_from(keys), unique=True, max_size=2))
    argv = []
    for key in chosen:
        value = draw(_number_text(paper.get(key, 1.0) or 1.0))  # signed: PID gains are <= 0
        argv += ["--gain", f"{key}={value}"]
    return argv


@st.composite
def _actual_options(draw, system: str) -> list[str]:
    ex = PAPER_EXAMPLES[system]
    keys = list(ex.actual_keys) + ["mass"]
    chosen = draw(st.lists(st.sampled_from(keys), unique=True, max_size=1))
    return [a for key in chosen for a in ("--actual", f"{key}={draw(_number_text(ex.actual_params.get(key, 1.0)))}")]


#: the set-ups whose compiled runs are shared (each is compiled once per test session); the step
#: cap keeps a forced stiff adaptive run (--force past the step estimate) to about a second
_CAP = ["--max-steps", "5000"]
_SPH_FIXED = ["--t1", "1e-3", "--dt", "1e-4"]
_SPH_ADAPTIVE = ["--t1", "1e-3", "--rtol", "1e-6", "--atol", "1e-9", *_CAP]
_TRI_ADAPTIVE = ["--t1", "1e-3", *_CAP]  # the paper's rtol 1e-8, atol 1e-12


@st.composite
def _run_argv(draw, json_paths: dict) -> list[str]:
    system = draw(st.sampled_from(list(PAPER_EXAMPLES)))
    if system == "spherical-pendulum":
        controller = draw(st.sampled_from(list(CONTROLLERS)))
        stepping = draw(st.sampled_from([_SPH_FIXED, _SPH_FIXED, _SPH_ADAPTIVE])) if controller == "diag-smc" \
            else _SPH_FIXED
    else:
        controller, stepping = "matrix-smc", _TRI_ADAPTIVE  # PID's gains are exercised on the spherical
    argv = ["run", system, "--controller", controller, *stepping]
    argv += draw(_gain_options(system, controller)) + draw(_actual_options(system))
    if draw(st.booleans()):
        argv.append("--force")
    return argv + _json_choice(draw, json_paths)


def _time_value(valid: str):
    bad = st.one_of(st.sampled_from(_HOSTILE), st.floats(max_value=0.0).map(repr),
                    st.sampled_from(["inf", "-inf", "nan"]))
    return _weighted((4, st.just(valid)), (1, bad))


def _json_choice(draw, json_paths: dict) -> list[str]:
    return json_paths[draw(_weighted((2, st.just("none")), (2, st.just("file")), (1, st.just("folder")),
                                     (1, st.just("below-a-file"))))]


@st.composite
def _time_argv(draw, json_paths: dict) -> list[str]:
    """Random --t1/--dt/--rtol/--atol/--max-steps/--solver: invalid values, the shared valid ones, huge step
    counts and the issue's one-step example (valid values are those of the shared compiled set-ups)."""
    system = draw(st.sampled_from(list(PAPER_EXAMPLES)))
    argv = ["run", system]
    mode = draw(st.sampled_from(["fixed", "adaptive", "huge", "issue"]))
    solvers = ["dopri5", "DOPRI5", "kvaerno5", "rk99", ""]
    if mode == "huge":  # never --force: these would run for days
        argv += draw(st.sampled_from([["--t1=1e6", "--dt=1e-6"], ["--t1=1e300", "--dt=1e-300"],
                                      ["--t1=1e9", "--dt=0.1"], ["--t1=1e6", "--rtol=1e-6", "--atol=1e-9"]]))
    elif mode == "issue":
        argv = ["run", "spherical-pendulum", "--t1=0.05", "--dt=20"]
    else:
        argv.append(f"--t1={draw(_time_value('1e-3'))}")
        if mode == "fixed" and system == "spherical-pendulum":
            argv.append(f"--dt={draw(_time_value('1e-4'))}")
        elif mode == "adaptive":
            solvers.remove("kvaerno5")  # an adaptive Kvaerno5 would be one more compile
            tol = ("1e-6", "1e-9") if system == "spherical-pendulum" else ("1e-8", "1e-12")
            present = draw(st.sampled_from(["both", "both", "rtol", "atol"]))
            if present in ("both", "rtol"):
                argv.append(f"--rtol={draw(_time_value(tol[0]))}")
            if present in ("both", "atol"):
                argv.append(f"--atol={draw(_time_value(tol[1]))}")
            cap = draw(_weighted((4, st.just("5000")), (1, st.sampled_from(["0", "-5", "1.5"]))))
            argv.append(f"--max-steps={cap}")
    if draw(st.booleans()):
        solver = draw(_weighted((3, st.sampled_from(solvers[:2])), (1, st.sampled_from(solvers[2:]))))
        argv.append(f"--solver={solver}")
    if mode != "huge" and draw(st.booleans()):
        argv.append("--force")
    return argv + _json_choice(draw, json_paths)


_OPTIONS = ("--gain", "--actual", "--t1", "--dt", "--rtol", "--atol", "--max-steps", "--solver", "--json",
            "--controller", "--force")


def _option_values(argv: list[str]) -> list[tuple[str, str]]:
    """(option, value) pairs of a ``run`` command line (``--force`` has the value "")."""
    pairs, i = [], 2
    while i < len(argv):
        opt, eq, value = argv[i].partition("=")
        if opt == "--force":
            pairs.append((opt, ""))
        elif eq:
            pairs.append((opt, value))
        else:
            pairs.append((opt, argv[i + 1]))
            i += 1
        i += 1
    return pairs


def _obviously_bad(argv: list[str], bad_json: set[str]) -> set[str]:
    """The options whose values are wrong on their own (not a number, not finite, <= 0, unknown solver,
    unusable --json, one tolerance without the other): one of them must be named when the run is refused."""
    def number(v):
        try:
            return float(v)
        except ValueError:
            return None

    bad = set()
    for opt, value in _option_values(argv):
        if opt in ("--gain", "--actual"):
            x = number(value.partition("=")[2])
            if x is None or not math.isfinite(x):
                bad.add(opt)
        elif opt in ("--t1", "--dt", "--rtol", "--atol"):
            x = number(value)
            if x is None or not (math.isfinite(x) and x > 0):
                bad.add(opt)
        elif opt == "--max-steps" and not (value.isdigit() and int(value) > 0):
            bad.add(opt)
        elif opt == "--solver" and value.lower() not in s.closedloop.settings.SOLVERS:
            bad.add(opt)
        elif opt == "--json" and value in bad_json:
            bad.add(opt)
    given = {opt for opt, _ in _option_values(argv)}
    if len(given & {"--rtol", "--atol"}) == 1:  # one tolerance without the other
        bad |= {"--rtol", "--atol"}
    return bad


def _check_outcome(argv: list[str], rc: int, stdout: str, err: str, json_file: str | None,
                   bad_json: set[str]) -> str:
    """The contract of the module docstring; returns the outcome's name for the tally."""
    assert "Traceback" not in err and "Traceback" not in stdout, err
    if rc == 2:
        message = err.strip().splitlines()[-1]
        assert message.startswith(("smcjax run: error:", "usage:")) or "error:" in message, message
        bad = _obviously_bad(argv, bad_json)
        named = [o for o in (bad or _OPTIONS) if o in message]
        assert named, f"exit 2 without naming {sorted(bad) or 'an option'}: {message!r} for {argv}"
        assert json_file is None, f"exit 2 but --json was written: {argv}"
        DETAILS[("exit 2", min(named, key=message.index))] += 1
        return "exit 2 (refused, option named)"
    assert rc in (0, 1), (rc, argv)
    data = None
    if json_file is not None:
        with open(json_file) as f:
            data = json.load(f)
        os.remove(json_file)
    if rc == 0:
        assert "DIVERGED" not in err
        if data is not None:
            assert data["diverged"] is False and data["solver"]["status"] == "successful"
            values = np.concatenate([np.ravel(np.asarray(data[k], float)) for k in s.METRIC_INFO])
            assert np.all(np.isfinite(values)), f"exit 0 with a non-finite metric: {argv}"
            assert max(data["max_abs_error"]) <= ERROR_BOUND_FACTOR * math.pi
        return "exit 0 (finite metrics)"
    assert "DIVERGED: " in err
    if data is not None:
        assert data["diverged"] is True and data["divergence_reason"] in ("solver", "nonfinite", "error_bound")
    why = err[err.index("DIVERGED: ") + 10:].split(";")[0].split(":")[0].split(" (")[0]
    DETAILS[("exit 1", why)] += 1
    return "exit 1 (diverged, reason printed)"


@contextlib.contextmanager
def _json_targets():
    """``--json`` choices: none, a file in a folder still to be created, a folder, a path below a file."""
    root = tempfile.mkdtemp(prefix="smcjax-reliability-")
    afile = os.path.join(root, "a.txt")
    with open(afile, "w") as f:
        f.write("x")
    good = os.path.join(root, "out", "o.json")
    try:
        yield ({"none": [], "file": ["--json", good], "folder": ["--json", root],
                "below-a-file": ["--json", os.path.join(afile, "o.json")]}, good, {root, os.path.join(afile, "o.json")})
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _property(strategy, label: str, max_examples: int, capsys):
    with _json_targets() as (paths, json_file, bad_json):
        @settings(max_examples=max_examples, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                         HealthCheck.data_too_large])
        @given(strategy(paths))
        def check(argv):
            rc, stdout, err = _run(argv, capsys)
            wants_json = "--json" in argv and argv[argv.index("--json") + 1] == json_file
            wrote = json_file if os.path.exists(json_file) else None
            if rc in (0, 1) and wants_json:
                assert wrote is not None, f"exit {rc} without writing --json: {argv}"
            OUTCOMES[(label, _check_outcome(argv, rc, stdout, err, wrote, bad_json))] += 1

        check()
    tally = {k[1]: v for k, v in OUTCOMES.items() if k[0] == label}
    with capsys.disabled():
        print(f"\n{label}: {sum(tally.values())} examples: {dict(sorted(tally.items()))}")
        print(f"  so far, by option named / divergence reason: {dict(sorted(DETAILS.items()))}")
    return tally


def test_property_every_gain_and_parameter(capsys):
    """Random gain and actual-parameter values (all controllers, both systems): 0, 1 or 2, as promised."""
    tally = _property(_run_argv, "gains/parameters", 120, capsys)
    assert {"exit 0 (finite metrics)", "exit 2 (refused, option named)"} <= set(tally)


def test_property_time_and_solver_options(capsys):
    """Random --t1/--dt/--rtol/--atol/--solver values, huge step counts and the issue's one-step example."""
    tally = _property(_time_argv, "time/solver options", 80, capsys)
    assert {"exit 0 (finite metrics)", "exit 1 (diverged, reason printed)",
            "exit 2 (refused, option named)"} <= set(tally)
