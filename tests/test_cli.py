"""`smcjax run`: the JSON contract, the printed summary and errors for unknown names."""

import builtins
import errno
import json
import subprocess
import sys

import pytest

from smcjax.cli import build_parser, main, parse_key_values, resolve_run_settings
from smcjax.cli.options import check_output_dir
from smcjax.errors import ConfigError

KEYS = ["max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control", "total_variation",
        "max_uncertainty_inf_norm", "final_constraint_residual", "solver"]


def test_run_writes_the_documented_json(tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = main(["run", "spherical-pendulum", "--t1", "0.05", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    for key in KEYS:
        assert key in data
    for key in KEYS[:5]:
        assert len(data[key]) == 3
    assert isinstance(data["max_uncertainty_inf_norm"], float)
    assert len(data["final_constraint_residual"]) == 2
    assert data["solver"]["name"] == "Dopri5" and data["solver"]["steps"] == 500
    assert data["solver"]["status"] == "successful"
    solver = data["solver"]  # SolverSettings.to_dict() + statistics
    assert (solver["solver"], solver["dt"], solver["rtol"], solver["atol"], solver["t1"]) == ("dopri5", 1e-4, None,
                                                                                             None, 0.05)
    assert solver["adaptive"] is False and solver["accepted_steps"] == 500 and solver["wall_time_s"] > 0
    assert data["controller"] == "diag-smc" and data["gains"]["gamma"] == 2.0
    assert "max_abs_error" in capsys.readouterr().out


def test_run_gain_and_actual_overrides(tmp_path):
    out = tmp_path / "o.json"
    rc = main(["run", "spherical-pendulum", "--controller", "sign-smc", "--gain", "gamma=3",
               "--actual", "m=5.5", "--t1", "0.02", "--json", str(out)])
    data = json.loads(out.read_text())
    assert rc == 0 and data["gains"]["gamma"] == 3.0 and data["actual"]["m"] == 5.5
    assert data["max_abs_control"][0] > 5.0  # K/m with Γ = 3 (Eq. (31)) ≈ 6 m/s²


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "spherical-pendulum", "--gain", "lambda=3"], "has no gain(s) lambda"),
        (["run", "spherical-pendulum", "--actual", "m1=3"], "unknown actual parameter"),
        (["run", "spherical-pendulum", "--gain", "eps=0"], "'eps' = 0.0 is out of range"),
        (["run", "spherical-pendulum", "--gain", "eps"], "expects KEY=VALUE"),
        (["run", "spherical-pendulum", "--solver", "rk99"], "unknown solver"),
        (["run", "spherical-pendulum", "--controller", "lqr"], "invalid choice"),
        (["run", "pendulum"], "unknown system 'pendulum'; give one of: spherical-pendulum, triple-pendulum"),
        (["run", "no-such-arm.xml"], "SYSTEM 'no-such-arm.xml': no such file"),
    ],
)
def test_unknown_names_are_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_console_script_entry_point():
    proc = subprocess.run([sys.executable, "-m", "smcjax.cli", "run", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "--controller" in proc.stdout


def _exit2(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--gain", "b=20", "--gain", "b=30"], "--gain b is given twice"),
        (["--actual", "m=5", "--actual", "m=6"], "--actual m is given twice"),
        (["--actual", "g=nan"], "--actual g: must be a finite number"),
        (["--actual", "m=inf"], "--actual m: must be a finite number"),
        (["--gain", "eps=-inf"], "--gain eps: must be a finite number"),
        (["--rtol", "0", "--atol", "1e-9"], "--rtol must be finite and > 0"),
        (["--rtol", "1e-6", "--atol", "0"], "--atol must be finite and > 0"),
        (["--rtol", "-1", "--atol", "1e-9"], "--rtol must be finite and > 0"),
        (["--rtol", "nan", "--atol", "1e-9"], "--rtol must be finite and > 0"),
        (["--rtol", "1e-6"], "--rtol was given without --atol"),
        (["--dt", "1e-4", "--atol", "1e-3"], "--atol was given without --rtol"),
        (["--dt", "0"], "--dt must be finite and > 0"),
        (["--t1", "inf"], "--t1 must be finite and > 0"),
        (["--t1", "-1"], "--t1 must be finite and > 0"),
    ],
)
def test_bad_values_are_errors_naming_the_option(extra, message, capsys, monkeypatch):
    """Issue 12 items 3-4: nothing silently replaced, refused before any compute."""
    monkeypatch.setattr("smcjax.cli.run.simulate", _must_not_simulate)
    assert message in _exit2(["run", "spherical-pendulum", *extra], capsys)


def _must_not_simulate(*args, **kwargs):
    raise AssertionError("the simulation started although the options were invalid")


def test_parse_key_values():
    assert parse_key_values(["b=10", " eps = 1e-3"], "--gain") == {"b": 10.0, "eps": 1e-3}
    assert parse_key_values(None, "--gain") == {}
    for bad, message in ((["b=1", "b =2"], "given twice"), (["=1"], "expects KEY=VALUE"),
                         (["b=x"], "is not a number"), (["b=nan"], "finite")):
        with pytest.raises(ConfigError, match=message):
            parse_key_values(bad, "--spread")


def _settings(*argv):
    return resolve_run_settings(build_parser().parse_args(["run", *argv]))["settings"]


def test_one_solver_settings_object():
    """The example's set-up is used only when no stepping option is given; --dt with tolerances is
    the adaptive initial step; ``sim`` is ``settings.simulate_kwargs()``."""
    sph = _settings("spherical-pendulum")
    assert (sph.dt, sph.rtol, sph.atol, sph.adaptive, sph.t1) == (1e-4, None, None, False, 10.0)
    tri = _settings("triple-pendulum")
    assert (tri.dt, tri.rtol, tri.atol, tri.adaptive) == (None, 1e-8, 1e-12, True)
    fixed = _settings("triple-pendulum", "--dt", "1e-5", "--t1", "0.1", "--solver", "bosh3")
    assert (fixed.dt, fixed.rtol, fixed.atol, fixed.solver) == (1e-5, None, None, "bosh3")
    with pytest.raises(ConfigError, match="solver kvaerno5 is implicit.*--rtol and --atol"):
        _settings("triple-pendulum", "--dt", "1e-5", "--t1", "0.1", "--solver", "kvaerno5")
    init = _settings("spherical-pendulum", "--dt", "1e-4", "--rtol", "1e-6", "--atol", "1e-9")
    assert init.adaptive and init.dt == 1e-4 and "dt0=0.0001" in init.describe()
    s = resolve_run_settings(build_parser().parse_args(["run", "triple-pendulum", "--t1", "0.5"]))
    assert s["sim"]["t1"] == 0.5 and s["sim"]["rtol"] == 1e-8 and s["sim"]["atol"] == 1e-12


def test_json_path_is_checked_before_the_run(tmp_path, capsys, monkeypatch):
    """Issue 12 item 5: a folder, a path below a file or an unwritable folder is refused up front."""
    monkeypatch.setattr("smcjax.cli.run.simulate", _must_not_simulate)
    run = ["run", "spherical-pendulum", "--t1", "0.01", "--json"]
    assert "is a folder" in _exit2([*run, str(tmp_path)], capsys)
    afile = tmp_path / "a.txt"
    afile.write_text("x")
    assert "is a file, not a folder" in _exit2([*run, str(afile / "sub" / "o.json")], capsys)
    locked = tmp_path / "locked"
    locked.mkdir()
    real_open = builtins.open

    def refusing_open(path, *args, **kwargs):  # a folder the process cannot write into (os.access is not asked:
        if str(path).startswith(str(locked)):  # it says yes to root everywhere); the write probe finds out
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(builtins, "open", refusing_open)
        assert "cannot create the file (Permission denied)" in _exit2([*run, str(locked / "o.json")], capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "locked"]  # nothing left behind
    with pytest.raises(ConfigError, match="--out .*is an existing file"):
        check_output_dir(str(afile), "--out")
    check_output_dir(str(tmp_path / "new" / "dir"), "--out")  # missing folders are fine
    assert not (tmp_path / "new").exists()


def test_json_parent_folders_are_created(tmp_path):
    out = tmp_path / "new" / "deeper" / "o.json"
    assert main(["run", "spherical-pendulum", "--t1", "0.05", "--json", str(out)]) == 0  # compiled above
    data = json.loads(out.read_text())
    assert data["solver"]["steps"] == 500 and data["t1"] == 0.05


def test_only_smcjax_errors_exit_2(monkeypatch, capsys):
    """A ConfigError is a user error (exit 2); any other ValueError is a bug and propagates."""
    def user_error(args):
        raise ConfigError("--gain b: out of range")

    def bug(args):
        raise ValueError("an internal shape mismatch")

    monkeypatch.setattr("smcjax.cli.run.run_command", user_error)
    assert "smcjax run: error: --gain b: out of range" in _exit2(["run", "spherical-pendulum"], capsys)
    monkeypatch.setattr("smcjax.cli.run.run_command", bug)
    with pytest.raises(ValueError, match="internal shape mismatch"):
        main(["run", "spherical-pendulum"])


def test_a_bug_shows_its_traceback():
    code = ("import sys, smcjax.cli.run as r\n"
            "def bug(args):\n    raise ValueError('an internal shape mismatch')\n"
            "r.run_command = bug\n"
            "from smcjax.cli import main\nsys.exit(main(['run', 'spherical-pendulum']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback (most recent call last)" in proc.stderr and "internal shape mismatch" in proc.stderr
