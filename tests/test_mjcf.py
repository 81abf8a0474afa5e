"""MJCF robots through MuJoCo MJX (smcjax.systems.mjcf, smcjax.systems.task_space).

Outside models come from installed packages (gymnasium's reacher/pusher, dm_control's reacher
and Kinova Jaco); each test skips, saying which package is missing, when it is absent.
M(q) and Q(q, q̇) are checked against MuJoCo's C library (mj_fullM, qfrc_passive − qfrc_bias
after mj_forward) at random states, with nominal and drawn parameters.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the [mjx] extra (mujoco, mujoco-mjx) is not installed")
pytest.importorskip("mujoco.mjx", reason="the [mjx] extra (mujoco-mjx) is not installed")

import smcjax  # noqa: E402
from smcjax.closedloop.signals import closed_loop_signals, initial_state  # noqa: E402
from smcjax.errors import ConfigError  # noqa: E402
from smcjax.systems.loader import mjcf_example  # noqa: E402
from smcjax.systems.mjcf import MjcfSystem  # noqa: E402
from smcjax.systems.task_space import (  # noqa: E402
    KinematicChain,
    default_circle,
    end_effector,
    point_kinematics,
    task_space_constraint,
)

ARM = os.path.join(os.path.dirname(smcjax.__file__), "systems", "models", "two_link_arm.xml")


def package_model(package: str, relative: str) -> str:
    """Path of a model file shipped in an installed package, or skip the test naming the package."""
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        pytest.skip(f"package {package!r} (ships {relative}) is not installed; pip install '.[test]'")
    path = os.path.join(spec.submodule_search_locations[0], relative)
    if not os.path.isfile(path):
        pytest.skip(f"{package} has no {relative} in this version")
    return path


#: (id, package or None, path, options, site/body, q0 inside the ranges)
MODELS = [
    ("two-link-arm", None, ARM, {}, "hand", None),
    ("gymnasium-reacher", "gymnasium", "envs/mujoco/assets/reacher.xml", {}, "fingertip", [0.3, 1.0]),
    ("gymnasium-pusher", "gymnasium", "envs/mujoco/assets/pusher.xml", {"contacts": "disable"}, "tips_arm",
     [0.1, 0.3, -0.2, -1.0, 0.3, -0.5, 0.2]),
    ("dm-control-reacher", "dm_control", "suite/reacher.xml", {}, "finger", [0.3, 1.0]),
    ("kinova-jaco", "dm_control", "third_party/kinova/jaco_arm.xml",
     {"contacts": "disable", "frictionloss": "ignore", "actuation": "all"}, "wristsite",
     [0.0, 3.0, 1.5, 0.5, 1.0, 0.0]),  # the model has no <actuator>: every joint an ideal motor
]


def load(case, **extra) -> tuple[MjcfSystem, str, str]:
    _, package, path, options, point, q0 = case
    path = path if package is None else package_model(package, path)
    return MjcfSystem.from_xml(path, q0=q0, **options, **extra), path, point


def random_states(system: MjcfSystem, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo = np.array([-np.pi if b is None else b[0] for b in system.limits])
    hi = np.array([np.pi if b is None else b[1] for b in system.limits])
    q = lo + (hi - lo) * rng.uniform(0.05, 0.95, (k, system.n))
    return q, rng.normal(size=(k, system.n)) * 2.0


def mujoco_c(path, system: MjcfSystem, q, qd, params=None):
    """M and qfrc_passive − qfrc_bias of MuJoCo's C library, rows/columns of the chosen joints."""
    m = mujoco.MjModel.from_xml_path(path)
    for name, value in (params or {}).items():
        kind, _, element = name.partition(":")
        if kind == "mass":
            b = m.body(element).id
            m.body_inertia[b] *= value / m.body_mass[b]
            m.body_mass[b] = value
        elif kind in ("damping", "armature"):
            getattr(m, f"dof_{kind}")[m.joint(element).dofadr[0]] = value
        else:
            m.opt.gravity[:] = value * np.asarray(system.gravity_direction)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(system.qpos_ref)
    d.qpos[list(system.qpos_index)] = q
    d.qvel[list(system.dof_index)] = qd
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, M, d.qM) if hasattr(d, "qM") else mujoco.mj_fullM(m, d, M)
    idx = np.asarray(system.dof_index)
    return M[np.ix_(idx, idx)], (d.qfrc_passive - d.qfrc_bias)[idx], d


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(np.asarray(b))), 1e-300))


@pytest.mark.parametrize("dynamics", ["tree", "mjx"])
@pytest.mark.parametrize("case", MODELS, ids=[c[0] for c in MODELS])
def test_mass_matrix_and_forces_match_mujoco_c(case, dynamics):
    """M(q) and Q(q, q̇) (Eq. (1)) vs mj_fullM and qfrc_passive − qfrc_bias to 1e-12 relative,
    at 3 random states, nominal and with every parameter drawn, from the rigid-body tree (CRBA +
    Newton–Euler) and from MJX; and the site/body pose of the point (chain and MJX kinematics)
    vs MuJoCo's."""
    system, path, point = load(case, dynamics=dynamics)
    assert system.dynamics == dynamics
    rng = np.random.default_rng(1)
    drawn = {k: v * rng.uniform(0.7, 1.3) for k, v in system.parameters().items()}
    batch = jax.jit(jax.vmap(lambda s, q, qd: s.mass_matrix_and_forces(q, qd), in_axes=(None, 0, 0)))
    chain = KinematicChain.of(system, point)
    qs, qds = random_states(system, 3)
    for params in (None, drawn):
        s = system if params is None else system.with_parameters(params)
        Ms, Qs = batch(s, jnp.asarray(qs), jnp.asarray(qds))
        for q, qd, M, Q in zip(qs, qds, Ms, Qs, strict=True):
            M_c, Q_c, d = mujoco_c(path, system, q, qd, params)
            assert rel(M, M_c) <= 1e-12 and rel(Q, Q_c) <= 1e-12, (rel(M, M_c), rel(Q, Q_c))
            kind, i = system.point_index(point)
            p_c = d.site_xpos[i] if kind == "site" else d.xpos[i]
            R_c = (d.site_xmat[i] if kind == "site" else d.xmat[i]).reshape(3, 3)
            p, R = chain(jnp.asarray(q))
            assert np.allclose(p, p_c, rtol=0, atol=1e-12) and np.allclose(R, R_c, rtol=0, atol=1e-12)
    p_mjx, R_mjx = point_kinematics(system, point, "mjx")(jnp.asarray(qs[0]))
    p, R = chain(jnp.asarray(qs[0]))
    assert np.allclose(p, p_mjx, atol=1e-12) and np.allclose(R, R_mjx, atol=1e-12)


def test_tree_is_the_default_and_mjx_the_fallback():
    """dynamics=None picks the tree; a model with gravity compensation (which the tree does not
    compute) falls back to MJX with a note, and dynamics='tree' refuses it, naming the reason."""
    assert MjcfSystem.from_xml(ARM).dynamics == "tree"
    floating = _xml(f'<body gravcomp="1"><joint name="a"/>{LINK}</body>', MOTOR_A)
    s = MjcfSystem.from_xml_string(floating)
    assert s.dynamics == "mjx" and "gravity compensation" in s.describe()
    with pytest.raises(ConfigError, match="dynamics='tree' cannot compute this model.*gravcomp"):
        MjcfSystem.from_xml_string(floating, dynamics="tree")
    with pytest.raises(ConfigError, match="dynamics must be one of tree, mjx"):
        MjcfSystem.from_xml(ARM, dynamics="fast")
    assert MjcfSystem.from_xml(ARM).with_dynamics("mjx").dynamics == "mjx"


def test_tree_gradient_with_respect_to_a_mass():
    """d M/d mass and d Q/d mass through the tree (forward mode, and reverse mode of a weighted sum)
    vs central finite differences and vs MJX's derivatives, for the Jaco's third link (inertia
    scaled with its mass), at a random state."""
    system, _, _ = load(MODELS[-1])
    name = "mass:b_3"
    q, qd = (jnp.asarray(x[0]) for x in random_states(system, 1, seed=3))
    m0 = system.parameters()[name]
    W, w = (jnp.asarray(np.random.default_rng(4).normal(size=shape)) for shape in ((6, 6), (6,)))

    def mq(s, m):
        return s.with_parameters({name: m}).mass_matrix_and_forces(q, qd)

    tree, mjx_ = system.with_dynamics("tree"), system.with_dynamics("mjx")
    d_tree = jax.jit(jax.jacfwd(lambda m: mq(tree, m)))(m0)
    d_mjx = jax.jit(jax.jacfwd(lambda m: mq(mjx_, m)))(m0)
    h = 1e-5 * m0
    f = jax.jit(lambda m: mq(tree, m))
    (Mp, Qp), (Mm, Qm) = f(m0 + h), f(m0 - h)
    for ad, fd, ref in zip(d_tree, ((Mp - Mm) / (2 * h), (Qp - Qm) / (2 * h)), d_mjx, strict=True):
        scale = float(jnp.max(jnp.abs(ad)))
        assert scale > 0
        np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-8 * scale)
        np.testing.assert_allclose(ad, ref, rtol=1e-10, atol=1e-12 * scale)
    weighted = jax.jit(jax.grad(lambda m: jnp.sum(W * mq(tree, m)[0]) + w @ mq(tree, m)[1]))(m0)
    np.testing.assert_allclose(weighted, jnp.sum(W * d_tree[0]) + w @ d_tree[1], rtol=1e-12)


def test_parameters_named_and_traced():
    """mass:BODY (inertia scaled with it), damping/armature:JOINT, gravity; vmap over 4 mass draws."""
    s = MjcfSystem.from_xml(ARM)
    assert s.parameter_names == ("mass:upper_arm", "mass:forearm", "damping:shoulder", "damping:elbow",
                                 "armature:shoulder", "armature:elbow", "gravity")
    assert s.parameters()["mass:forearm"] == pytest.approx(0.8) and s.parameters()["gravity"] == pytest.approx(9.81)
    heavy = s.with_parameters({"mass:forearm": 1.6})
    b = s.body_names.index("forearm")
    np.testing.assert_allclose(heavy.model.body_inertia[b], 2.0 * np.asarray(s.model.body_inertia[b]), rtol=1e-15)
    masses = jnp.array([0.8, 0.9, 1.0, 1.2])
    q = s.q0
    Ms = jax.jit(jax.vmap(lambda m: s.with_parameters({"mass:forearm": m}).mass_matrix(q)))(masses)
    for m, M in zip(masses, Ms, strict=True):
        np.testing.assert_allclose(M, s.with_parameters({"mass:forearm": float(m)}).mass_matrix(q), rtol=1e-14)
    assert not np.allclose(Ms[0], Ms[-1])
    with pytest.raises(ConfigError, match="mass:elbow.*allowed: mass:upper_arm"):
        s.with_parameters({"mass:elbow": 1.0})


# ----------------------------------------------------------------------------------------------
# refusals
# ----------------------------------------------------------------------------------------------

def _xml(body: str, extra: str = "", option: str = "") -> str:
    return f'<mujoco><compiler angle="radian"/><option {option}/><worldbody>{body}</worldbody>{extra}</mujoco>'


LINK = '<geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" mass="1" contype="0" conaffinity="0"/>'
#: a motor on joint "a" (a model without any <actuator> is refused unless actuation="all")
MOTOR_A = '<actuator><motor joint="a"/></actuator>'


@pytest.mark.parametrize("xml, options, match", [
    (_xml(f'<body><freejoint name="float"/>{LINK}</body>'), {}, "joint 'float'.*free joint"),
    (_xml(f'<body name="b"><joint name="ball" type="ball"/>{LINK}</body>'), {}, "joint 'ball' \\(body 'b'\\).*ball"),
    (_xml(f'<body><joint name="a"/>{LINK}</body>', '<actuator><motor joint="a"/></actuator>'), {"joints": ["b"]},
     "no joint named 'b'; joints: a"),
    (_xml(f'<body><joint name="a"/>{LINK}<body pos="0.3 0 0"><joint name="passive"/>{LINK}</body></body>',
          '<actuator><motor joint="a"/></actuator>'), {"joints": ["a", "passive"]},
     "joint\\(s\\) passive have no joint actuator in the model \\(driven: a\\).*underactuated.*"
     "actuation = \"all\".*lock = \\[\"passive\"\\].*leave them out of joints"),
    (_xml(f'<body><joint name="a"/>{LINK}<body pos="0.3 0 0"><joint name="passive"/>{LINK}</body></body>',
          '<actuator><motor joint="a"/></actuator>'), {},
     "passive have no joint actuator.*underactuated.*\\[system\\] table.*"
     "actuation = \"all\".*lock = \\[\"passive\"\\]"),
    (_xml(f'<body><joint name="a"/>{LINK}<body pos="0.3 0 0"><joint name="passive"/>{LINK}</body></body>',
          '<actuator><motor joint="a"/><motor joint="passive"/></actuator>'), {"joints": ["a"]},
     "joint 'passive' moves with the chosen joints"),
    (_xml(f'<body><joint name="a" range="0.5 1" limited="true"/>{LINK}</body>', MOTOR_A), {},
     "joint 'a' starts at 0, outside or on its range \\[0.5, 1\\]"),
    (_xml(f'<body><joint name="a" range="-1 1" limited="true"/>{LINK}</body>', MOTOR_A), {"limits": "refuse"},
     "joint 'a' is limited to \\[-1, 1\\]"),
    (_xml(f'<body><joint name="a" frictionloss="0.5"/>{LINK}</body>', MOTOR_A), {},
     "joint\\(s\\) a \\(0.5\\) have dry friction.*frictionloss='ignore'"),
    (_xml(f'<body name="b1"><joint name="a"/>{LINK}</body><body name="b2" pos="0 1 0"><joint name="c"/>{LINK}</body>',
          '<equality><connect name="tie" body1="b1" body2="b2" anchor="0 0 0"/></equality>'), {},
     "equality constraint 'tie' \\(mjEQ_CONNECT\\) is active"),
    (_xml('<body name="link"><joint name="a" axis="0 1 0"/>'
          '<geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/></body>'
          '<geom name="floor" type="plane" pos="0 0 -0.4" size="1 1 0.1"/>', MOTOR_A), {},
     "contacts could act: geom 'floor' \\(body 'world'\\) and geom 'rod' \\(body 'link'\\).*contacts='disable'"),
    (_xml(f'<body><joint name="a"/>{LINK}</body>'), {"contacts": "maybe"}, "contacts must be one of refuse, disable"),
    (_xml(f'<body><joint name="a"/>{LINK}<body pos="0.3 0 0"><joint name="b"/>{LINK}</body></body>'), {},
     "the model has no <actuator>, so no joint is driven.*actuation = \"all\" in the study file's \\[system\\]"),
], ids=["free", "ball", "unknown-joint", "unactuated", "underactuated-one-step", "unchosen-in-chain",
        "limit-at-start", "limits-refuse", "frictionloss", "equality", "contacts", "bad-option", "no-actuator"])
def test_refusals_name_the_element(xml, options, match):
    with pytest.raises(ConfigError, match=match):
        MjcfSystem.from_xml_string(xml, **options)


def test_contact_filter_agrees_with_mujoco_and_can_be_disabled():
    """A rod that can hit the floor: refused; MuJoCo finds the same pair in contact at q = 0;
    contacts='disable' loads it (stated in describe()); excluded / non-colliding pairs pass."""
    arm = ('<body name="link"><joint name="a" axis="0 1 0"/>'
           '<geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/></body>'
           '<geom name="floor" type="plane" pos="0 0 -0.4" size="1 1 0.1"/>')
    m = mujoco.MjModel.from_xml_string(_xml(arm, MOTOR_A))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    touching = {tuple(sorted((m.geom(c.geom1).name, m.geom(c.geom2).name))) for c in d.contact[: d.ncon]}
    assert touching == {("floor", "rod")}
    s = MjcfSystem.from_xml_string(_xml(arm, MOTOR_A), contacts="disable")
    assert "contacts disabled" in s.describe() and "'floor'" in s.describe()
    excluded = _xml(arm.replace('<geom name="floor"', '<body name="base"><geom name="floor"').replace(
        'size="1 1 0.1"/>', 'size="1 1 0.1"/></body>'),
        '<contact><exclude body1="base" body2="link"/></contact>' + MOTOR_A)
    MjcfSystem.from_xml_string(excluded)  # the only pair is excluded: loads


# ----------------------------------------------------------------------------------------------
# task space and closed loop
# ----------------------------------------------------------------------------------------------

def test_task_space_constraint_matrices():
    """A = ∂φ/∂q equals the site Jacobian (MuJoCo's mj_jacSite) for the 3-D position; the default
    circle starts at the hand, lies in the arm's plane, and a straight (singular) arm is refused."""
    s = MjcfSystem.from_xml(ARM)
    q0 = s.q0
    assert end_effector(s) == "hand"
    circle, axes = default_circle(s, "hand", q0, radius=0.1)
    p0 = KinematicChain.of(s, "hand")(q0)[0]
    np.testing.assert_allclose(circle(0.0), p0, atol=1e-15)
    assert axes.shape == (2, 3) and abs(float(axes[:, 1] @ axes[:, 1])) < 1e-20  # x-z plane, y not a task axis
    con = task_space_constraint(s, "hand", circle, axes="xyz")
    A, _ = con.matrices(q0, jnp.zeros(2), 0.0)
    m = mujoco.MjModel.from_xml_path(ARM)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(q0)
    mujoco.mj_forward(m, d)
    jacp = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, None, m.site("hand").id)
    np.testing.assert_allclose(A, jacp, atol=1e-12)
    with pytest.raises(ConfigError, match="singular configuration"):
        default_circle(s, "hand", jnp.zeros(2))


def test_default_circle_stays_within_the_starts_reach():
    """The default circle (bare MJCF: radius 0.2 × the reach) is centred towards the shoulder: every point
    of it is no farther from the first joint than the start, so the two-link arm (0.5 + 0.4 m links,
    start 0.745 m out) can follow it; centred sideways it asked for 0.93 m and the default gains' design
    motion was not finite (``smcjax describe two_link_arm.xml`` exited 2)."""
    from smcjax.systems.task_space import _first_anchor

    s = MjcfSystem.from_xml(ARM)
    circle, axes = default_circle(s, "hand", s.q0)
    anchor = _first_anchor(s, s.q0)
    d = [float(np.linalg.norm(np.asarray(circle(t)) - anchor)) for t in np.linspace(0.0, circle.period, 101)]
    np.testing.assert_allclose(d[0], max(d), rtol=1e-12)
    assert min(d) > 0.5 * d[0]
    assert axes.shape == (2, 3) and abs(float(axes[0, 1])) < 1e-12 and abs(float(axes[1, 1])) < 1e-12  # x-z plane


def test_jaco_one_step_closed_loop_signals_are_finite():
    """A 6-DOF arm (Kinova Jaco, dm_control) with a 3-D fingertip circle (p = 3 < n = 6: the FECM's
    minimum-norm force, Eq. (8)) builds and its closed-loop signals at t0 are finite."""
    path = package_model("dm_control", "third_party/kinova/jaco_arm.xml")
    ex = mjcf_example(path, system_options=dict(contacts="disable", frictionloss="ignore", actuation="all"),
                      q0=[0.0, 3.0, 1.5, 0.5, 1.0, 0.0], t1=0.5)
    problem = ex.problem()
    controller = smcjax.make_controller("matrix-smc", ex.gains["matrix-smc"])
    sig = jax.jit(lambda p, c: closed_loop_signals(p, c, 0.0, initial_state(p, c)))(problem, controller)
    for name, value in sig._asdict().items():
        assert np.all(np.isfinite(value)), name
    A, b = problem.constraint.matrices(problem.q0, problem.qd0, 0.0)
    assert A.shape == (3, 6) and np.linalg.matrix_rank(np.asarray(A)) == 3
    np.testing.assert_allclose(A @ sig.qdd, b, atol=1e-9)  # Eq. (4): the nominal motion meets A q̈ = b


@pytest.mark.slow
def test_two_link_arm_tracks_a_circle_under_mass_uncertainty():
    """Matrix SMC (Eqs. (42), (46)-(48)) keeps the +20 %-mass arm on the nominal motion: max|e| is
    more than 100 times smaller than without control; 4 mass draws vmapped in one run."""
    ex = mjcf_example(ARM, q0=[-0.3, 1.2], task={"radius": 0.1, "period": 2.0}, t1=0.5)
    controller = smcjax.make_controller("matrix-smc", ex.gains["matrix-smc"])
    base = ex.actual_params
    draws = {k: jnp.full(4, v) for k, v in base.items()}
    draws["mass:upper_arm"] = jnp.array([1.0, 1.2, 0.8, 1.1])
    draws["mass:forearm"] = jnp.array([0.8, 0.96, 0.64, 0.9])
    sim = dict(t1=ex.t1, dt=None, rtol=ex.rtol, atol=ex.atol)
    res = smcjax.simulate_batch(smcjax.example_builder(ex), draws, controller, method="diffrax", **sim)
    err = np.asarray(res.metrics.max_abs_error)
    assert not np.any(np.asarray(res.diverged)) and np.all(np.isfinite(err))
    free = smcjax.simulate(ex.problem(), smcjax.NoControl(), **sim)
    assert np.all(err[1] < 0.01 * np.asarray(free.metrics.max_abs_error)), (err[1], free.metrics.max_abs_error)
    assert np.max(err[0]) < 1e-8  # draw 0 is the nominal arm: no error to correct


@pytest.mark.slow
def test_gradient_of_a_metric_with_respect_to_a_mass():
    """d ISE / d mass:forearm through the closed loop (reverse mode, diffrax's checkpointed adjoint)
    vs central finite differences of the same fixed-step simulation."""
    ex = mjcf_example(ARM, q0=[-0.3, 1.2], task={"radius": 0.1}, t1=0.2)
    controller = smcjax.make_controller("matrix-smc", ex.gains["matrix-smc"])

    def ise(m):
        r = smcjax.simulate(ex.problem(actual={"mass:forearm": m}), controller, t1=0.2, dt=2.5e-4)
        return jnp.sum(r.metrics.integral_squared_error)

    m0, h = 0.96, 1e-4
    value, d_ad = jax.jit(jax.value_and_grad(ise))(jnp.asarray(m0))
    f = jax.jit(ise)
    d_fd = (f(m0 + h) - f(m0 - h)) / (2 * h)
    assert float(value) > 0 and float(d_ad) != 0.0
    np.testing.assert_allclose(d_ad, d_fd, rtol=1e-5)


@pytest.mark.slow
def test_own_robot_page_mjcf_example_runs(monkeypatch):
    """The "Your own robot (MJCF)" Python block (docs/how-to/own-robot.md) runs as written and tracks the circle."""
    root = pathlib.Path(__file__).resolve().parents[1]
    page = root / "docs" / "how-to" / "own-robot.md"
    blocks = [b for b in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
              if "MjcfSystem.from_xml" in b]
    assert len(blocks) == 1
    monkeypatch.chdir(root)
    namespace: dict = {}
    exec(compile(blocks[0], str(page.relative_to(root)), "exec"), namespace)
    result = namespace["result"]
    assert result.status_name() == "successful"
    assert float(result.metrics.max_abs_error.max()) < 5e-3
