"""SYSTEM specs (smcjax.systems.loader): paper names, package.module:attribute, MJCF files, study files."""

from __future__ import annotations

import importlib.util
import os
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax
from smcjax.cli import build_parser
from smcjax.cli.tune import training_settings
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.signals import closed_loop_signals, initial_state
from smcjax.errors import ConfigError
from smcjax.systems.loader import (
    EXAMPLE_ATTRIBUTES,
    SystemExample,
    expand_patterns,
    package_file,
    resolve_system,
)

HAVE_MJX = importlib.util.find_spec("mujoco") is not None and importlib.util.find_spec("mujoco.mjx") is not None
needs_mjx = pytest.mark.skipif(not HAVE_MJX, reason="the [mjx] extra (mujoco, mujoco-mjx) is not installed")
MODELS = os.path.join(os.path.dirname(smcjax.__file__), "systems", "models")

PENDULUM_MODULE = '''
"""A user's own system for smcjax, written as a module: a 1-DOF pendulum holding a swinging angle."""
import jax.numpy as jnp
import smcjax
from smcjax.systems import make_example


def lagrangian(q, qd, t, p):
    return 0.5 * p["m"] * p["l"] ** 2 * qd[0] ** 2 + p["m"] * 9.81 * p["l"] * jnp.cos(q[0])


def build(nominal, actual):
    def system(p):
        return smcjax.LagrangianSystem(lagrangian=lagrangian, params={"m": p["m"], "l": 0.5})
    return smcjax.TrackingProblem(
        nominal=system(nominal), actual=system(actual),
        constraint=smcjax.HolonomicConstraint(phi=lambda q, t: q - 0.2 * jnp.sin(3.0 * t), alpha=20.0, beta=100.0),
        q0=jnp.array([0.05]), qd0=jnp.zeros(1))


def example():
    return make_example("my-pendulum", build, nominal={"m": 1.0}, actual={"m": 1.2}, coordinates=["theta"], unit="rad",
                        gains={"matrix-smc": {"b": 10.0, "k": 5.0, "gamma": 5.0, "eps": 0.05, "lambda_max": 0.5}},
                        t1=0.05, spread={"m": 0.2})


EXAMPLE = example()
NOT_AN_EXAMPLE = 42
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = f"user_system_{os.getpid()}_{abs(hash(str(tmp_path))) % 10**6}"
    (tmp_path / f"{name}.py").write_text(PENDULUM_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


def test_paper_names_resolve_to_the_registry():
    assert resolve_system("triple-pendulum") is smcjax.get_example("triple-pendulum")


def test_module_attribute_spec_round_trips_to_a_runnable_example(user_module):
    """``package.module:function`` and ``package.module:ATTRIBUTE`` give an example with everything
    the CLI reads; it runs (simulate) and batches (simulate_batch over 2 draws), and is found again
    by its name."""
    ex = resolve_system(f"{user_module}:example")
    assert isinstance(ex, SystemExample)
    assert all(hasattr(ex, a) for a in EXAMPLE_ATTRIBUTES)
    assert ex.actual_keys == ("m",) and ex.actual_params == {"m": 1.2} and ex.default_spread == {"m": 0.2}
    assert resolve_system("my-pendulum") is ex and ex.source == f"{user_module}:example"
    again = resolve_system(f"{user_module}:EXAMPLE")
    assert again.name == ex.name and again.coordinates == ("theta",)
    controller = smcjax.make_controller(ex.default_controller, ex.gains[ex.default_controller])
    settings = SolverSettings.resolve(ex)
    assert settings.adaptive and settings.t1 == 0.05
    result = smcjax.simulate(ex.problem(actual={"m": 1.1}), controller, **settings.simulate_kwargs())
    assert result.status_name() == "successful" and np.all(np.isfinite(result.metrics.max_abs_error))
    draws = {"m": jnp.array([0.9, 1.2])}
    batch = smcjax.simulate_batch(smcjax.example_builder(ex), draws, controller, method="diffrax",
                                  **settings.simulate_kwargs())
    assert not np.any(np.asarray(batch.diverged))


@pytest.mark.parametrize("spec, match", [
    ("no-such-system", "unknown system 'no-such-system'; give one of: spherical-pendulum"),
    ("missing.xml", "SYSTEM 'missing.xml': no such file"),
    ("missing.toml", "SYSTEM 'missing.toml': no such file"),
    ("no_such_module_xyz:example", "cannot import 'no_such_module_xyz'"),
    ("no_such_package_xyz:models/arm.xml", "package 'no_such_package_xyz' is not installed"),
    ("smcjax:systems/models/nothing.xml", "package 'smcjax' has no file 'systems/models/nothing.xml'"),
    ("", "SYSTEM must be a non-empty string"),
])
def test_bad_specs_are_refused_clearly(spec, match):
    with pytest.raises(ConfigError, match=match):
        resolve_system(spec)


def test_module_spec_errors(user_module):
    with pytest.raises(ConfigError, match="has no attribute 'nothing'"):
        resolve_system(f"{user_module}:nothing")
    with pytest.raises(ConfigError, match="int is not an example \\(missing name"):
        resolve_system(f"{user_module}:NOT_AN_EXAMPLE")


def test_glob_patterns_expand_over_parameter_names():
    names = ("mass:a", "mass:b", "damping:j", "gravity")
    assert expand_patterns({"mass:*": 0.2, "mass:b": 0.1}, names, "spread") == {"mass:a": 0.2, "mass:b": 0.1}
    with pytest.raises(ConfigError, match="spread: 'inertia:\\*' matches no parameter; parameters: mass:a"):
        expand_patterns({"inertia:*": 0.1}, names, "spread")
    with pytest.raises(ConfigError, match="must be finite"):
        expand_patterns({"gravity": float("nan")}, names, "actual")


def _study(tmp_path, body: str) -> str:
    path = tmp_path / "study.toml"
    path.write_text(textwrap.dedent(body))
    return str(path)


ARM_XML = 'mjcf = "smcjax:systems/models/two_link_arm.xml"\n'


@needs_mjx
@pytest.mark.parametrize("body, match", [
    ('[system]\nmjcf = "arm.xml"\n[bogus]\n', "unknown key\\(s\\) bogus; allowed: name, description"),
    ('[system]\n', "\\[system\\] needs mjcf"),
    ('[system]\n' + ARM_XML + 'colour = "red"\n', "\\[system\\]: unknown key\\(s\\) colour"),
    ('[system]\n' + ARM_XML + '[task]\nradius = 0.1\nshape = "square"\n',
     "\\[task\\]: unknown key\\(s\\) shape"),
    ('[system]\n' + ARM_XML + '[simulation]\nrtol = 1e-6\n',
     "give both rtol and atol"),
    ('[system]\n' + ARM_XML + '[initial]\nq0 = [0.0, 0.0]\n',
     "singular configuration"),
    ('name = "triple-pendulum"\n[system]\n' + ARM_XML + '[initial]\nq0 = [-0.3, 1.2]\n',
     "name 'triple-pendulum' is taken by the paper's example"),
    ('this is not toml', "cannot read it"),
], ids=["unknown-table", "no-mjcf", "unknown-system-option", "unknown-task-key", "rtol-alone", "singular-start",
        "paper-name", "not-toml"])
def test_study_file_errors(tmp_path, body, match):
    with pytest.raises(ConfigError, match=match):
        resolve_system(_study(tmp_path, body))


@needs_mjx
def test_study_file_round_trips_to_a_runnable_example(tmp_path):
    """A TOML study naming a packaged MJCF: every table lands in the example, which builds a
    problem whose closed-loop signals at t0 are finite; the shipped study file resolves too."""
    path = _study(tmp_path, """
        name = "arm-study"
        [system]
        mjcf = "smcjax:systems/models/two_link_arm.xml"
        [initial]
        q0 = [-0.3, 1.2]
        [task]
        point = "hand"
        radius = 0.05
        period = 1.0
        [actual]
        "mass:*" = 1.1
        [spread]
        "mass:forearm" = 0.3
        [controller]
        default = "matrix-smc"
        [controller.gains.matrix-smc]
        b = 8.0
        k = 2.0
        gamma = 4.0
        eps = 0.05
        lambda_max = 0.8
        [simulation]
        t1 = 0.25
        dt = 1e-4
    """)
    ex = resolve_system(path)
    assert ex.name == "arm-study" and ex.coordinates == ("shoulder", "elbow") and ex.unit == "rad"
    assert ex.actual_params["mass:upper_arm"] == 1.1 and ex.actual_params["mass:forearm"] == 1.1
    assert ex.nominal_params["mass:forearm"] == pytest.approx(0.8)
    assert ex.default_spread == {"mass:forearm": 0.3}
    assert ex.gains["matrix-smc"]["b"] == 8.0 and ex.gains_source["matrix-smc"] == "study file"
    assert (ex.t1, ex.dt, ex.rtol, ex.atol) == (0.25, 1e-4, None, None)
    assert resolve_system(path) is ex and ex.source == path  # loaded once per path and modification time
    problem = ex.problem(actual={"mass:forearm": 1.0})
    controller = smcjax.make_controller("matrix-smc", ex.gains["matrix-smc"])
    sig = jax.jit(lambda p, c: closed_loop_signals(p, c, 0.0, initial_state(p, c)))(problem, controller)
    assert all(np.all(np.isfinite(v)) for v in sig)
    np.testing.assert_allclose(problem.constraint.residual(problem.q0, problem.qd0, 0.0), 0.0, atol=1e-15)
    shipped = resolve_system(os.path.join(MODELS, "two_link_arm.toml"))
    assert shipped.name == "two-link-arm" and shipped.actual_params["mass:forearm"] == pytest.approx(0.96)
    # smcjax tune on a user's system trains on its own set-up (t1 capped at 1 s) unless told otherwise
    for p, expect in ((path, dict(t1=0.25, dt=1e-4, rtol=None)),
                      (os.path.join(MODELS, "two_link_arm.toml"),
                       dict(t1=min(shipped.t1, 1.0), dt=None, rtol=shipped.rtol))):
        s = training_settings(build_parser().parse_args(["tune", p]), resolve_system(p))
        assert (s.t1, s.dt, s.rtol) == (expect["t1"], expect["dt"], expect["rtol"]), (p, s)
    assert shipped.gains_source["matrix-smc"].startswith("smcjax choice")
    assert package_file("smcjax", "systems/models/two_link_arm.xml") == os.path.join(MODELS, "two_link_arm.xml")
    bare = resolve_system("smcjax:systems/models/two_link_arm.xml")  # an MJCF file alone: the defaults
    assert bare.name == "two_link_arm" and bare.default_controller == "matrix-smc"
    assert bare.actual_params["mass:forearm"] == pytest.approx(1.2 * 0.8)  # every mass +20 %
    assert bare.default_spread == {"mass:upper_arm": 0.2, "mass:forearm": 0.2, "damping:shoulder": 0.2,
                                   "damping:elbow": 0.2}
    np.testing.assert_allclose(bare.problem().q0, [-0.3, 1.2])  # the keyframe "home"


@needs_mjx
@pytest.mark.slow
def test_sweep_of_a_study_file_system(tmp_path):
    """run_sweep on the shipped two-link-arm study: 16 draws from its own [spread], none diverged,
    and the matrix SMC keeps every draw's error small."""
    from smcjax.studies.sweep import run_sweep  # reason: studies sit above systems; only this test needs them

    ex = resolve_system(os.path.join(MODELS, "two_link_arm.toml"))
    r = run_sweep(ex, draws=16, spread=ex.default_spread, t1=0.2, rtol=ex.rtol, atol=ex.atol,
                  out=str(tmp_path / "sweep"), progress=False)
    diverged = np.asarray(r.arrays["diverged"])
    assert diverged.shape == (16,) and not diverged.any()
    err = np.asarray(r.arrays["max_abs_error"])
    assert np.all(np.isfinite(err)) and err.max() < 5e-3
    assert np.ptp(r.params()["mass:forearm"]) > 0 and np.ptp(r.params()["damping:elbow"]) > 0
