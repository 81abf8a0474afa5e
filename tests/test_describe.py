"""``smcjax describe SYSTEM [--json]`` (issue 20): joints, parameters, task, gains and their derivation, engine."""

from __future__ import annotations

import json
import pathlib

import pytest

from smcjax.cli import main
from smcjax.cli.describe import describe_system

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARM = str(ROOT / "smcjax" / "systems" / "models" / "two_link_arm.toml")


def test_paper_systems_are_described():
    sph = describe_system("spherical-pendulum")
    assert [j["name"] for j in sph["joints"]] == ["x", "y", "z"]
    assert {p["name"]: p["spread"] for p in sph["parameters"]} == {"m": 0.2, "g": 0.1, "cd": 0.25}
    assert sph["controller"]["default"] == "diag-smc" and sph["controller"]["gains"]["gamma"] == 2.0
    assert "paper" in sph["controller"]["source"] and "51a" in sph["task"]["text"]
    assert sph["engine"]["engine"] == "fixed-step"
    tri = describe_system("triple-pendulum")
    assert tri["unit"] == "rad" and tri["controller"]["default"] == "matrix-smc"
    assert tri["engine"]["engine"] == "adaptive" and tri["engine"]["method"] == "rodas5p"
    assert "stiff" in tri["engine"]["reason"]


def test_cli_describe_prints_and_writes_json(capsys, tmp_path):
    assert main(["describe", "triple-pendulum"]) == 0
    text = capsys.readouterr().out
    for part in ("joints (3)", "uncertain parameters", "m1", "±10 %", "task:", "controller: matrix-smc",
                 "engine (smcjax sweep, auto): adaptive / rodas5p"):
        assert part in text
    out = tmp_path / "d.json"
    assert main(["describe", "spherical-pendulum", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["system"] == "spherical-pendulum"
    capsys.readouterr()
    assert main(["describe", "spherical-pendulum", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["engine"]["engine"] == "fixed-step"


def test_describe_refuses_an_unknown_system(capsys):
    with pytest.raises(SystemExit) as err:
        main(["describe", "no-such-robot"])
    assert err.value.code == 2 and "unknown system 'no-such-robot'" in capsys.readouterr().err


def test_an_mjcf_study_file_is_described():
    pytest.importorskip("mujoco.mjx", reason="the [mjx] extra is not installed")
    d = describe_system(ARM)
    joints = {j["name"]: j for j in d["joints"]}
    assert joints["shoulder"]["type"] == "hinge" and joints["shoulder"]["range"] is None
    assert joints["elbow"]["range"] == [-2.8, 2.8] and joints["elbow"]["actuators"][0]["gear"] == 1.0
    assert joints["elbow"]["force_limit"] is None and joints["elbow"]["force_unit"] == "N·m"
    params = {p["name"]: p for p in d["parameters"]}
    assert params["mass:upper_arm"]["nominal"] == 1.0 and params["mass:upper_arm"]["actual"] == 1.2
    assert params["damping:elbow"]["spread"] == 0.2 and params["gravity"]["spread"] is None
    assert d["task"]["kind"] == "circle" and d["task"]["point"] == "hand" and d["task"]["radius"] == 0.1
    c = d["controller"]
    assert c["default"] == "matrix-smc" and "nominal FECM motion" in c["source"]
    design = c["derivation"]
    assert design["corners"] == 16 and design["samples"] == 41  # 4 spread parameters: all 2^4 corners
    assert c["gains"]["gamma"] == pytest.approx(max(1.0, float(f"{1.5 * design['max_uncertainty']:.2g}")))
    assert c["gains"]["lambda_max"] == pytest.approx(float(f"{1.5 * design['max_mass_eigenvalue']:.3g}"))
    assert d["engine"]["engine"] == "adaptive" and "the per-draw adaptive kernel" in d["engine"]["reason"]
