"""`smcjax run`: the JSON contract, the printed summary and errors for unknown names."""

import json
import subprocess
import sys

import pytest

from smcjax.cli import main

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
        (["run", "pendulum"], "invalid choice"),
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
