"""Study files, issue 20: joint-space references, default gains along the task, actuator limits and
units, inert MJCF flags, one-step underactuation refusal (every refusal a ConfigError naming the key)."""

from __future__ import annotations

import json
import os
import pathlib
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx", reason="the [mjx] extra (mujoco, mujoco-mjx) is not installed")

from smcjax.cli import main  # noqa: E402
from smcjax.errors import ConfigError  # noqa: E402
from smcjax.systems.loader import load_study, mjcf_example, spread_corners  # noqa: E402
from smcjax.systems.mjcf import MjcfSystem, _plain_mjx_error  # noqa: E402
from smcjax.systems.task_space import JointSinusoid, JointSpline  # noqa: E402

jax.config.update("jax_enable_x64", True)
ROOT = pathlib.Path(__file__).resolve().parents[1]
ARM_XML = str(ROOT / "smcjax" / "systems" / "models" / "two_link_arm.xml")


def _arm(task, **kw):
    return mjcf_example(ARM_XML, name=kw.pop("name", "arm-test"), q0=[-0.3, 1.2], task=task,
                        gains={"matrix-smc": {"b": 10.0, "k": 5.0, "gamma": 5.0, "eps": 0.05, "lambda_max": 1.0}},
                        **kw)


# ---------------------------------------------------------------------------------------------- references


def test_joint_sinusoid_passes_through_q0_and_starts_on_its_velocity():
    ex = _arm({"kind": "joints", "amplitude": [0.2, 0.3], "period": [2.0, 1.0], "phase": [0.0, 0.5]})
    assert ex.task["kind"] == "joints" and ex.task["form"] == "sinusoid about q0"
    p = ex.problem()
    np.testing.assert_allclose(p.constraint.residual(p.q0, p.qd0, 0.0), 0.0, atol=1e-15)
    np.testing.assert_allclose(p.constraint.rate(p.q0, p.qd0, 0.0), 0.0, atol=1e-14)  # q̇0 = q̇_r(0)
    np.testing.assert_allclose(p.qd0, [0.2 * np.pi, 0.3 * 2 * np.pi * np.cos(0.5)], rtol=1e-12)
    r = JointSinusoid(q0=[0.0], amplitude=[1.0], period=[4.0], phase=[0.0])
    np.testing.assert_allclose(r(1.0), [1.0], atol=1e-15)


def test_joint_spline_goes_through_its_waypoints_at_rest_at_the_ends():
    s = JointSpline.through([0.0, 0.5, 1.5], [[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]])
    for t, y in zip([0.0, 0.5, 1.5], [[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]], strict=True):
        np.testing.assert_allclose(s(jnp.asarray(t)), y, atol=1e-12)
    v = jax.jacfwd(s)
    np.testing.assert_allclose(v(jnp.asarray(0.0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(v(jnp.asarray(1.5)), 0.0, atol=1e-12)
    a = jax.jacfwd(v)  # C²: the acceleration is continuous at the inner knot
    np.testing.assert_allclose(a(jnp.asarray(0.5 - 1e-9)), a(jnp.asarray(0.5 + 1e-9)), atol=1e-5)
    ex = _arm({"kind": "joints", "joints": ["elbow"], "times": [0.0, 1.0], "waypoints": [[1.2], [1.4]]})
    assert ex.problem().constraint.residual(jnp.asarray([-0.3, 1.2]), jnp.zeros(2), 0.0).shape == (1,)


def test_joint_reference_from_a_module(tmp_path, monkeypatch):
    (tmp_path / "myref.py").write_text("import jax.numpy as jnp\n"
                                       "def ref(t):\n    return jnp.stack([-0.3 + 0.1 * jnp.sin(t), 1.2 + 0 * t])\n"
                                       "def bad(t):\n    return jnp.zeros(3)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    ex = _arm({"kind": "joints", "reference": "myref:ref"})
    assert ex.task["form"] == "function" and ex.task["start_velocity"] == pytest.approx([0.1, 0.0])
    with pytest.raises(ConfigError, match=r"reference myref:bad: returns shape \(3,\), expected \(2,\)"):
        _arm({"kind": "joints", "reference": "myref:bad"})


@pytest.mark.parametrize("task, match", [
    ({"kind": "spiral"}, "kind must be one of circle, hold, function, joints; got 'spiral'"),
    ({"kind": "joints"}, "needs amplitude .*or times \\+ waypoints.*or reference"),
    ({"kind": "joints", "amplitude": [0.1, 0.2, 0.3]}, "amplitude: a number or a list of 2 numbers"),
    ({"kind": "joints", "amplitude": 0.1, "period": 0}, "period: must be finite and > 0"),
    ({"kind": "joints", "joints": ["wrist"], "amplitude": 0.1},
     "joints: wrist; allowed \\(each once\\): shoulder, elbow"),
    ({"kind": "joints", "times": [0, 1], "waypoints": [[1.0, 2.0]]}, "waypoints: 2 rows .*got shape \\(1, 2\\)"),
    ({"kind": "joints", "times": [0, 1, 1], "waypoints": [[0, 0]] * 3},
     "times: at least 2 finite, strictly increasing"),
    ({"kind": "joints", "times": [0, 1]}, "needs both times .* and waypoints"),
    ({"kind": "joints", "amplitude": 0.1, "reference": "a:b"}, "give one of amplitude .*got reference, amplitude"),
    ({"kind": "joints", "amplitude": 0.1, "point": "hand"}, "point: not for kind = \"joints\""),
    ({"kind": "circle", "amplitude": 0.1}, "amplitude: only for kind = \"joints\""),
    ({"kind": "joints", "amplitude": 0.1, "alpha": -1}, "alpha: must be a finite number > 0"),
])
def test_task_refusals_name_the_key(task, match):
    with pytest.raises(ConfigError, match=match):
        _arm(task)


# ---------------------------------------------------------------------------------------------- default gains


def test_spread_corners_all_or_a_capped_set():
    nominal = {"mass:a": 1.0, "mass:b": 2.0, "damping:a": 0.1, "gravity": 9.81}
    corners = spread_corners(nominal, {"mass:a": 0.2, "mass:b": 0.2, "damping:a": 0.5})
    assert len(corners) == 8 and all(c["gravity"] == 9.81 for c in corners)
    assert {(round(c["mass:a"], 12), round(c["damping:a"], 12)) for c in corners} == {
        (1.2, 0.15), (1.2, 0.05), (0.8, 0.15), (0.8, 0.05)}
    many = {f"mass:{i}": 1.0 for i in range(10)}
    capped = spread_corners(many, dict.fromkeys(many, 0.1), limit=16)
    assert len(capped) == 16 and capped[0] == dict.fromkeys(many, 1.1) and capped[1] == dict.fromkeys(many, 0.9)


def test_default_gains_bound_the_uncertainty_along_the_task():
    """Γ from the nominal motion over the spread's corners, derived on first use, not at load."""
    ex = mjcf_example(ARM_XML, name="arm-gains", q0=[-0.3, 1.2], task={"radius": 0.1}, t1=1.0)
    assert ex.gains.is_derived("matrix-smc") and "pending=['matrix-smc']" in repr(ex.gains)
    g, design = ex.gains["matrix-smc"], ex.gains.design("matrix-smc")
    assert design["corners"] == 16 and design["t1"] == 1.0
    assert g["gamma"] >= 1.5 * design["max_uncertainty"] * 0.99  # 2-digit rounding
    # the at-rest value at q0 (the old rule's input) is below the along-the-task maximum
    assert design["max_uncertainty"] > 0 and g["lambda_max"] > design["max_mass_eigenvalue"]


# ---------------------------------------------------------------------------------------------- MJCF models

LIMITED = textwrap.dedent("""\
    <mujoco><compiler angle="radian"/><option gravity="0 0 -9.81"><flag energy="enable"/></option>
      <worldbody><body name="link"><joint name="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.02" mass="1" contype="0" conaffinity="0"/>
        <site name="tip" pos="0.4 0 0"/></body>
        <body name="cart" pos="0 1 0"><joint name="slider" type="slide" axis="1 0 0"/>
        <geom type="box" size="0.05 0.05 0.05" mass="1" contype="0" conaffinity="0"/></body></worldbody>
      <actuator><motor name="m_hinge" joint="hinge" gear="2" ctrlrange="-0.05 0.05"/>
        <motor name="m_slide" joint="slider" gear="10" ctrlrange="-1 1" forcerange="-3 3"/></actuator>
    </mujoco>""")


def test_actuator_limits_are_read_from_the_model_and_inert_flags_accepted():
    s = MjcfSystem.from_xml_string(LIMITED)
    table = {j["name"]: j for j in s.joint_table()}
    assert table["hinge"]["force_limit"] == pytest.approx(0.1) and table["hinge"]["force_unit"] == "N·m"
    assert table["slider"]["force_limit"] == pytest.approx(3.0) and table["slider"]["force_unit"] == "N"
    assert table["slider"]["actuators"][0] == {"name": "m_slide", "gear": 10.0, "ctrlrange": [-1.0, 1.0],
                                               "forcerange": [-3.0, 3.0]}
    assert any('<flag energy="enable"/>' in note for note in s.notes)
    assert "remove that attribute" in _plain_mjx_error(NotImplementedError("mjtEnableBit.mjENBL_FOO"))


def test_dm_control_acrobot_loads_and_its_underactuation_is_one_message():
    dm = pytest.importorskip("dm_control", reason="dm_control is not installed")
    xml = os.path.join(os.path.dirname(dm.__file__), "suite", "acrobot.xml")
    match = 'shoulder have no joint actuator.*actuation = "all".*lock = \\["shoulder"\\]'
    with pytest.raises(ConfigError, match=match):
        MjcfSystem.from_xml(xml)
    assert MjcfSystem.from_xml(xml, actuation="all").joint_names == ("shoulder", "elbow")


def test_run_reports_units_and_warns_when_the_force_exceeds_the_model(tmp_path, capsys):
    (tmp_path / "m.xml").write_text(LIMITED)
    (tmp_path / "s.toml").write_text(textwrap.dedent("""\
        name = "limited-arm"
        [system]
        mjcf = "m.xml"
        joints = ["hinge"]
        [task]
        kind = "joints"
        amplitude = 0.3
        period = 1.0
        [controller.gains.matrix-smc]
        b = 10.0
        k = 5.0
        gamma = 5.0
        eps = 0.05
        lambda_max = 0.5
        [simulation]
        t1 = 0.2
        """))
    assert load_study(str(tmp_path / "s.toml")).gains["matrix-smc"]["gamma"] == 5.0
    out = tmp_path / "r.json"
    assert main(["run", str(tmp_path / "s.toml"), "--json", str(out)]) == 0
    captured = capsys.readouterr()
    assert "[rad/s²]" in captured.out and "max_abs_control_force" in captured.out
    assert "exceeds the model's actuator limit" in captured.err and "hinge" in captured.err
    data = json.loads(out.read_text())
    assert data["units"]["max_abs_control"] == ["rad/s²"] and data["force_units"] == ["N·m"]
    assert data["force_limits"] == [pytest.approx(0.1)] and data["exceeded"] == ["hinge"]
    assert data["max_abs_control_force"][0] > 0.1


# ---------------------------------------------------------------------------------------------- shipped files

SHIPPED_STUDIES = sorted((ROOT / "smcjax" / "systems" / "models").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED_STUDIES, ids=lambda p: p.stem)
def test_every_shipped_study_file_loads(path):
    """The study files shipped in the package load as they are (the Jaco's lacked ``actuation`` once the
    refusal of actuator-less models came in, and only the slow-tier notebook found it)."""
    if "dm_control:" in path.read_text():
        pytest.importorskip("dm_control", reason="dm-control (the Jaco's model) is not installed")
    ex = load_study(str(path))
    assert ex.name and ex.source == str(path)
