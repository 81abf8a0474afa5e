"""Engines as values (issue 19): one ``select_engine`` rule, the keyword shim, engines recorded and hashed.

The rule is checked without compiling (select_engine only looks at the settings and, for an
adaptive request, runs the host-side step-stability guard); one small compiled comparison shows
that ``simulate_batch(build, params, controller, engine)`` and the keyword form are the same run.
"""

import dataclasses

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax.batch.adaptive as adaptive
from smcjax.batch import Adaptive, Diffrax, FixedStep, differentiated, example_builder, select_engine, simulate_batch
from smcjax.batch.dispatch import plan_gradients
from smcjax.closedloop.settings import SolverSettings
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.studies.sweep import run_sweep
from smcjax.studies.sweep.config import make_setup
from smcjax.systems import get_example

SPH = get_example("spherical-pendulum")
TRI = get_example("triple-pendulum")
SPH_SMC = make_controller("diag-smc", SPH.gains["diag-smc"])
TRI_SMC = make_controller("matrix-smc", TRI.gains["matrix-smc"])


def test_auto_rule_fixed_adaptive_diffrax():
    e, why = select_engine(SolverSettings(t1=0.5, dt=1e-4))
    assert isinstance(e, FixedStep) and (e.t1, e.dt) == (0.5, 1e-4) and "fixed step" in why
    # tolerances + a stiff nominal loop -> Rodas5P (the triple pendulum's paper gains, rate ~5e4 /s)
    e, why = select_engine(SolverSettings(t1=1.0, rtol=1e-7, atol=1e-9), TRI.problem(), TRI_SMC)
    assert isinstance(e, Adaptive) and e.method == "rodas5p" and "stiff" in why
    # without the problem the adaptive kernel takes the solver's explicit pair (simulate_batch's shim)
    e, _ = select_engine(dict(t1=1.0, rtol=1e-7, atol=1e-9, solver=diffrax.Tsit5()))
    assert isinstance(e, Adaptive) and e.method == "tsit5"
    # a diffrax-only option or an implicit solver -> diffrax, the reason says why
    e, why = select_engine(dict(t1=1.0, dt=1e-4, save_ts=jnp.linspace(0, 1, 3)))
    assert isinstance(e, Diffrax) and "save_ts" in why
    e, why = select_engine(dict(t1=1.0, rtol=1e-6, atol=1e-9, solver=diffrax.Kvaerno5()))
    assert isinstance(e, Diffrax) and "Kvaerno5" in why


def test_forced_methods_and_clear_errors():
    assert select_engine(dict(t1=1.0, rtol=1e-6, atol=1e-9), method="ros3p")[0].method == "ros3p"
    assert isinstance(select_engine(dict(t1=1.0, dt=1e-4), method="diffrax")[0], Diffrax)
    with pytest.raises(ConfigError, match="method must be one of"):
        select_engine(dict(t1=1.0, dt=1e-4), method="rk45")
    with pytest.raises(ConfigError, match="only apply to 'adaptive'"):
        select_engine(dict(t1=1.0, dt=1e-4, linsolve="lapack"), method="fixed-step")
    with pytest.raises(ConfigError, match="only apply to 'fixed-step'"):
        select_engine(dict(t1=1.0, dt=1e-4, unroll=2), method="diffrax")
    with pytest.raises(ConfigError, match="needs rtol and atol"):
        select_engine(dict(t1=1.0, dt=1e-4), method="adaptive")
    with pytest.raises(ConfigError, match="purpose"):
        select_engine(dict(t1=1.0, dt=1e-4), purpose="train")
    with pytest.raises(ConfigError, match="not both"):
        simulate_batch(example_builder(SPH), {"m": jnp.ones(2)}, SPH_SMC, FixedStep(0.1, 1e-4), dt=1e-4)


def test_gradient_rule_is_one_function():
    fixed, why = select_engine(dict(t1=0.2, dt=1e-4), purpose="gradient", checkpoints=10)
    assert fixed.lower_linalg is False and fixed.checkpoint_every == 200 and "reverse mode" in why
    ad = select_engine(dict(t1=1.0, rtol=1e-7, atol=1e-9), TRI.problem(), TRI_SMC)[0]
    assert differentiated(ad, inputs=8)[0].gradients == "forward"
    rev = differentiated(ad, inputs=9, checkpoints=50)[0]
    assert (rev.gradients, rev.checkpoints) == ("reverse", 50)
    with pytest.raises(ConfigError, match="needs the adaptive kernel"):
        differentiated(fixed, gradients="forward")
    assert isinstance(differentiated(Diffrax(1.0, {"dt": 1e-3}))[0].options["adjoint"],
                      diffrax.RecursiveCheckpointAdjoint)
    # plan_gradients is the same rule: its engines are select_engine's and differentiated's
    plan = plan_gradients(dict(t1=1.0, rtol=1e-7, atol=1e-9), TRI.problem(), TRI_SMC, inputs=4)
    assert plan.forward == ad and plan.gradient == differentiated(ad, inputs=4)[0]


def test_engine_records_round_trip_as_json():
    e = select_engine(dict(t1=1.0, rtol=1e-7, atol=1e-9), TRI.problem(), TRI_SMC)[0]
    d = e.to_dict()
    assert d == {"engine": "adaptive", "method": "rodas5p", "t1": 1.0, "rtol": 1e-7, "atol": 1e-9,
                 "gradients": "forward"}
    assert FixedStep(1.0, 1e-4).to_dict()["method"] == "dopri5"


def test_engine_form_equals_keyword_form():
    params = {"m": jnp.array([5.5, 6.5]), "g": jnp.full(2, 9.81), "cd": jnp.full(2, 0.47)}
    build = example_builder(SPH)
    a = simulate_batch(build, params, SPH_SMC, t1=0.01, dt=1e-4)
    b = simulate_batch(build, params, SPH_SMC, select_engine(dict(t1=0.01, dt=1e-4))[0])
    for k in ("max_abs_error", "control_cost", "integral_squared_error"):
        np.testing.assert_array_equal(getattr(a.metrics, k), getattr(b.metrics, k))


def test_sweep_records_its_engine_in_the_hashed_config(tmp_path, monkeypatch):
    kw = dict(draws=4, chunk=2, t1=0.01, rtol=1e-6, atol=1e-9, progress=False)
    setup = make_setup("spherical-pendulum", "diag-smc", **{k: v for k, v in kw.items() if k != "progress"})
    assert setup.config["engine"]["method"] == "rodas5p"  # the paper's gains are stiff (rate ~3e3 /s)
    assert setup.config["system_source"] == {"name": "spherical-pendulum", "kind": "paper",
                                             "source": "spherical-pendulum", "sha256": None}
    # a rule change between the first chunk and the resume: the engine differs -> refused, never mixed
    out = str(tmp_path / "sweep")
    monkeypatch.setattr(adaptive, "STIFF_RATE", 1e12)  # now the same loop counts as not stiff
    first = run_sweep("spherical-pendulum", "diag-smc", out=out, max_chunks=1, **kw)
    assert not first.complete and first.metadata["config"]["engine"]["method"] == "dopri5"
    monkeypatch.setattr(adaptive, "STIFF_RATE", 500.0)
    with pytest.raises(ConfigError, match="differs in: engine"):
        run_sweep("spherical-pendulum", "diag-smc", out=out, resume=True, **kw)
    # the same rule as the first run resumes
    monkeypatch.setattr(adaptive, "STIFF_RATE", 1e12)
    done = run_sweep("spherical-pendulum", "diag-smc", out=out, resume=True, **kw)
    assert done.complete and done.metadata["resume"]["chunks_reused"] == 1


def test_engines_are_eqx_modules_with_static_config():
    e = FixedStep(1.0, 1e-4)
    assert dataclasses.replace(e, lower_linalg=False).lower_linalg is False
    with pytest.raises(ConfigError, match="method must be one of"):
        Adaptive(t1=1.0, rtol=1e-6, atol=1e-9, method="rk4")
