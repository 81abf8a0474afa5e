"""The digital implementation in the studies (issue 21): one more engine value (``Sampled``), chosen by
``select_engine``, recorded in the hashed ``sweep.json``, reused by sweeps and tuning.

Small set-ups (spherical pendulum, 20 ms, Ts = 0.5 ms): the numbers of the sampled loop itself are
checked against the NumPy reference in tests/test_sampled.py.
"""

import re

import numpy as np
import pytest

from smcjax import Implementation
from smcjax.batch import Sampled, select_engine
from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.studies.sweep import run_sweep
from smcjax.studies.sweep.config import setup_from_config
from smcjax.studies.tune import tune

IMPL = Implementation(5e-4, noise={"q": 1e-6})
SWEEP = dict(draws=6, t1=0.02, progress=False)


def test_an_implementation_selects_the_sampled_engine():
    e, why = select_engine(SolverSettings(t1=1.0, dt=1e-4), implementation=IMPL)
    assert isinstance(e, Sampled) and e.dt == 1e-4 and "Ts = 0.0005 s" in why and "5 dopri5 sub-step" in why
    assert e.to_dict()["implementation"]["noise"]["q"] == 1e-6
    # an adaptive set-up: sub-steps of at most its initial step, else 1e-4
    assert select_engine(SolverSettings(t1=1.0, rtol=1e-6, atol=1e-9), implementation=IMPL)[0].dt == 1e-4
    with pytest.raises(ConfigError, match="runs on the sampled-data loop"):
        select_engine(SolverSettings(t1=1.0, dt=1e-4), method="rodas5p", implementation=IMPL)
    with pytest.raises(ConfigError, match="needs a digital implementation"):
        select_engine(SolverSettings(t1=1.0, dt=1e-4), method="sampled")
    assert Implementation.from_dict(IMPL.to_dict()).to_dict() == IMPL.to_dict()


@pytest.fixture(scope="module")
def sampled_sweep(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sampled") / "sweep")
    return out, run_sweep("spherical-pendulum", chunk=4, out=out, implementation=IMPL, **SWEEP)


def test_sampled_sweep_is_chunking_independent_and_recorded(sampled_sweep):
    out, a = sampled_sweep
    b = run_sweep("spherical-pendulum", chunk=6, implementation=IMPL, **SWEEP)
    for k in ("max_abs_error", "control_cost", "saturation_fraction_any", "diverged"):
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)
    config = a.metadata["config"]
    assert config["engine"]["engine"] == "sampled" and config["engine"]["implementation"]["sample_period"] == 5e-4
    assert setup_from_config(config).config == config  # merges and Dask workers rebuild the implementation
    # the noise matters (not a silent no-op): without it the errors differ
    c = run_sweep("spherical-pendulum", chunk=6, implementation=Implementation(5e-4), **SWEEP)
    assert not np.array_equal(a.arrays["max_abs_error"], c.arrays["max_abs_error"])


def test_resume_with_another_implementation_is_refused(sampled_sweep):
    out, _ = sampled_sweep
    with pytest.raises(ConfigError, match="differs in: engine"):
        run_sweep("spherical-pendulum", chunk=4, out=out, resume=True, implementation=Implementation(5e-4, delay=5e-4),
                  **SWEEP)


def test_tuning_trains_through_the_sampled_loop():
    res = tune("spherical-pendulum", draws=2, steps=1, t1=0.01, implementation=Implementation(5e-4))
    assert res.settings["engine"]["engine"] == "sampled" and res.settings["engine"]["gradients"] == "reverse"
    assert all(np.isfinite(h["loss"]) for h in res.history)


def test_the_tuned_run_command_carries_the_implementation():
    """``tuning.json``'s ``smcjax run`` command reproduces the implementation the gains were tuned for."""
    from smcjax.cli.implementation_options import implementation_from_args
    from smcjax.cli.parsers import build_parser
    from smcjax.studies.tune.evaluation import implementation_flags

    impl = Implementation(1e-3, delay=1e-3, noise={"q": 1e-5, "qd[1]": 2e-3}, force_limit=[28.0, 28.0, 30.0],
                          anti_windup="conditional", seed=3)
    args = build_parser().parse_args(["run", "spherical-pendulum", *implementation_flags(impl.to_dict()).split()])
    assert implementation_from_args(args).to_dict() == impl.to_dict()


def test_worst_case_search_through_the_sampled_loop():
    from smcjax.studies.worst_case_search import worst_case

    r = worst_case("spherical-pendulum", metric="max_abs_error", implementation=IMPL, t1=0.02, starts=2, steps=1,
                   sweep_draws=4)
    assert r.report["engine"]["engine"] == "sampled"
    ref = r.report["reference"]
    assert "sampled loop" in ref["describe"] and np.isfinite(ref["value"])
    # the reference (sub-steps 4x finer, same Ts and noise) agrees with the search's value
    assert ref["value"] == pytest.approx(r.report["worst"]["value"], rel=1e-3)


def test_a_study_file_can_ask_for_a_digital_implementation(tmp_path):
    """``[implementation]`` in a study file: the same keys as the CLI options; refusals name the table."""
    import shutil

    from smcjax.systems import default_implementation, resolve_system
    from smcjax.systems.loader import package_file

    study = package_file("smcjax", "systems/models/two_link_arm.toml")
    shutil.copy(package_file("smcjax", "systems/models/two_link_arm.xml"), tmp_path)
    text = open(study).read()
    good = tmp_path / "digital.toml"
    good.write_text(text + '\n[implementation]\nsample_period = 1e-3\ndelay = 1e-3\nnoise = {q = 1e-5}\n'
                    'force_limit = 20.0\nanti_windup = "conditional"\n')
    impl = default_implementation(resolve_system(str(good)))
    assert impl.to_dict() == Implementation(1e-3, delay=1e-3, noise={"q": 1e-5}, force_limit=20.0,
                                            anti_windup="conditional").to_dict()
    for bad, match in (("delay = 1e-3\n", r"\[implementation\] sample_period: is needed"),
                       ("sample_period = 1e-3\nlag = 1\n", "unknown key"),
                       ("sample_period = -1.0\n", r"\[implementation\].*sample_period")):
        path = tmp_path / "bad.toml"
        path.write_text(text + "\n[implementation]\n" + bad)
        with pytest.raises(ConfigError, match=match):
            resolve_system(str(path))


# --- drawn implementation parameters (issue 21, build 2) -------------------------------------------

TS = 5e-4
DRAWN = dict(delay=(0.0, 2 * TS), force_limit=(3.0, 6.0))


@pytest.fixture(scope="module")
def drawn_sweep():
    impl = Implementation(TS, noise={"q": 1e-6})
    return impl, run_sweep("spherical-pendulum", draws=3, t1=0.01, chunk=2, progress=False, implementation=impl,
                           spread={"m": 0.2, **DRAWN})


def test_a_sweep_over_delay_and_force_limit_equals_single_sampled_runs(drawn_sweep):
    """Each draw's delay and force limit are traced inputs of one program; draw i equals a single
    sampled run built from scratch with that delay and limit (and noise stream i)."""
    import smcjax as s
    from smcjax.closedloop.sampled import simulate_sampled

    impl, r = drawn_sweep
    a = r.arrays
    assert np.all((a["param_delay"] >= 0) & (a["param_delay"] <= 2 * TS))
    assert np.all((a["param_force_limit"] >= 3) & (a["param_force_limit"] <= 6))
    ex = s.get_example("spherical-pendulum")
    ctrl = s.make_controller("diag-smc", ex.gains["diag-smc"])
    for i in range(3):
        actual = {k: float(a[f"param_{k}"][i]) for k in ex.actual_keys}
        one = simulate_sampled(ex.problem(actual=actual), ctrl,
                               Implementation(TS, noise={"q": 1e-6}, delay=float(a["param_delay"][i]),
                                              force_limit=float(a["param_force_limit"][i])),
                               t1=0.01, dt=1e-4, draw_index=i)
        np.testing.assert_allclose(a["max_abs_error"][i], np.asarray(one.metrics.max_abs_error), rtol=1e-10)
        np.testing.assert_allclose(a["control_cost"][i], np.asarray(one.metrics.control_cost), rtol=1e-10)
        assert a["saturation_fraction_any"][i] == float(one.saturation_fraction_any)
    # recorded in the hashed configuration, rebuilt by merges / Dask workers
    config = r.metadata["config"]
    assert config["uncertainty"]["names"][-2:] == ["delay", "force_limit"]
    assert config["uncertainty"]["intervals"] == {"delay": [0.0, 2 * TS], "force_limit": [3.0, 6.0]}
    assert config["engine"]["implementation"]["max_delay"] == 2 * TS
    assert setup_from_config(config).config == config


def test_drawn_implementation_parameters_keep_the_physical_draws_and_chunking(drawn_sweep):
    impl, r = drawn_sweep
    b = run_sweep("spherical-pendulum", draws=3, t1=0.01, chunk=3, progress=False, implementation=impl,
                  spread={"m": 0.2, **DRAWN})
    for k in ("max_abs_error", "control_cost", "param_delay", "param_force_limit"):
        np.testing.assert_array_equal(r.arrays[k], b.arrays[k], err_msg=k)
    from smcjax.studies.uncertainty import UncertaintySet

    plain = UncertaintySet(("m", "g", "cd"), {"m": 5.0, "g": 9.0, "cd": 0.6}, {"m": 0.2}).sample(0, np.arange(3))
    np.testing.assert_array_equal(r.arrays["param_m"], plain["m"])  # the m stream is unchanged


def test_drawn_implementation_parameters_refuse_bad_input():
    from smcjax.cli.options import parse_spread
    from smcjax.studies.sweep.config import make_setup

    with pytest.raises(ConfigError, match="need a digital implementation"):
        make_setup("spherical-pendulum", draws=2, spread={"delay": (0.0, 1e-3)})
    with pytest.raises(ConfigError, match="give an interval instead"):
        make_setup("spherical-pendulum", draws=2, spread={"delay": 0.5}, implementation=Implementation(TS))
    with pytest.raises(ConfigError, match="force_limit.*> 0"):
        make_setup("spherical-pendulum", draws=2, spread={"force_limit": (0.0, 5.0)},
                   implementation=Implementation(TS))
    with pytest.raises(ConfigError, match="interval LO:HI is for the implementation parameters"):
        make_setup("spherical-pendulum", draws=2, spread={"m": (4.0, 6.0)}, implementation=Implementation(TS))
    with pytest.raises(ConfigError, match="noise:qd.*velocity='difference'"):
        make_setup("spherical-pendulum", draws=2, spread={"noise:qd": (0.0, 1e-3)},
                   implementation=Implementation(TS, velocity="difference"))
    with pytest.raises(ConfigError, match="tuning draws the actual system's parameters only"):
        tune("spherical-pendulum", draws=2, steps=1, t1=0.01, spread={"delay": 0.1}, implementation=Implementation(TS))
    assert parse_spread(["m=0.2", "delay=0:1e-3", "noise:q=0:2e-5"]) == {"m": 0.2, "delay": (0.0, 1e-3),
                                                                         "noise:q": (0.0, 2e-5)}
    with pytest.raises(ConfigError, match="not an interval"):
        parse_spread(["delay=0:x"])
    # a fraction around the implementation's own value
    setup = make_setup("spherical-pendulum", draws=2, spread={"force_limit": 0.25, "noise:q": 0.5},
                       implementation=Implementation(TS, noise={"q": 1e-5}, force_limit=20.0))
    assert setup.uncertainty.bounds()["force_limit"] == (15.0, 25.0)
    assert setup.uncertainty.bounds()["noise:q"] == pytest.approx((5e-6, 1.5e-5))


@pytest.mark.slow
def test_worst_case_delay_is_at_least_as_bad_as_a_grid():
    """The worst-case search over delay ∈ [0, 2 Ts] (projected ascent through the sampled loop, plus
    the interval's ends) finds a delay at least as bad as a 9-point grid over the same interval."""
    import jax.numpy as jnp

    import smcjax as s
    from smcjax.batch.sampled import simulate_sampled_batch_from_params
    from smcjax.studies.worst_case_search import worst_case

    impl = Implementation(TS)
    r = worst_case("spherical-pendulum", metric="max_abs_error", implementation=impl,
                   spread={"delay": (0.0, 2 * TS)}, fixed={"m": 6.0}, t1=0.02, starts=2, steps=3, sweep_draws=4)
    worst = r.report["worst"]
    assert r.report["box"]["searched"] == ["delay"] and 0 <= worst["params"]["delay"] <= 2 * TS
    ex = s.get_example("spherical-pendulum")
    grid = np.linspace(0.0, 2 * TS, 9)
    fixed = r.report["box"]["fixed"]
    params = {k: jnp.full(9, fixed[k]) for k in ex.actual_keys}
    res = simulate_sampled_batch_from_params(s.example_builder(ex), {**params, "delay": jnp.asarray(grid)},
                                             s.make_controller("diag-smc", ex.gains["diag-smc"]),
                                             impl.for_bounds({"delay": (0.0, 2 * TS)}), t1=0.02, dt=1e-4)
    on_grid = np.asarray(res.metrics.max_abs_error).max(axis=1)
    assert worst["value"] >= on_grid.max() * (1 - 1e-9), (worst, on_grid)
    assert r.report["reference"]["value"] == pytest.approx(worst["value"], rel=1e-2)


# --- MJCF actuator limits as the default force limit (issue 21) -----------------------------------------


def _limited_arm(tmp_path, elbow='forcelimited="true" forcerange="-3 3"'):
    """The two-link arm study with actuator limits: shoulder ctrlrange ±2 × gear 5 = 10 N·m, elbow ``elbow``."""
    from smcjax.systems.loader import package_file

    xml = open(package_file("smcjax", "systems/models/two_link_arm.xml")).read()
    xml = xml.replace('<motor joint="shoulder" gear="1"/>',
                      '<motor joint="shoulder" gear="5" ctrllimited="true" ctrlrange="-2 2"/>')
    xml = xml.replace('<motor joint="elbow" gear="1"/>', f'<motor joint="elbow" gear="1" {elbow}/>')
    (tmp_path / "arm_limited.xml").write_text(xml)
    toml = open(package_file("smcjax", "systems/models/two_link_arm.toml")).read()
    toml = toml.replace('mjcf = "two_link_arm.xml"', 'mjcf = "arm_limited.xml"')
    (tmp_path / "arm_limited.toml").write_text(toml.replace('name = "two-link-arm"', f'name = "arm-{tmp_path.name}"'))
    return str(tmp_path / "arm_limited.toml")


def test_model_actuator_limits_are_the_default_force_limit(tmp_path):
    from smcjax.studies.sweep.config import make_setup
    from smcjax.systems import resolve_system
    from smcjax.systems.actuator_limits import describe_force_limit, force_limit_report, implementation_for

    ex = resolve_system(_limited_arm(tmp_path))
    impl = implementation_for(ex, Implementation(1e-3))
    assert impl.force_limit_source == "model" and np.asarray(impl.force_limit).tolist() == [10.0, 3.0]
    rep = force_limit_report(ex, impl)
    assert rep == {"model": [10.0, 3.0], "used": [10.0, 3.0], "source": "model"}
    assert "from the model's actuators" in describe_force_limit(rep)
    # an explicit limit overrides; the continuous loop does not clip; both still report the model's
    given = implementation_for(ex, Implementation(1e-3, force_limit=50.0))
    assert given.force_limit_source == "given" and float(given.force_limit) == 50.0
    assert "given; overrides" in describe_force_limit(force_limit_report(ex, given))
    assert implementation_for(ex, None) is None
    assert force_limit_report(ex, None) == {"model": [10.0, 3.0], "used": None, "source": "continuous"}
    # paper systems have no model limits: nothing changes
    from smcjax import get_example

    assert implementation_for(get_example("spherical-pendulum"), IMPL) is IMPL
    # recorded in a sweep's hashed configuration, rebuilt by merges
    setup = make_setup(ex, draws=2, t1=0.01, implementation=Implementation(1e-3))
    rec = setup.config["engine"]["implementation"]
    assert rec["force_limit"] == [10.0, 3.0] and rec["force_limit_source"] == "model"
    assert setup_from_config(setup.config).config == setup.config


def test_an_unlimited_joint_keeps_no_limit(tmp_path):
    from smcjax.systems import resolve_system
    from smcjax.systems.actuator_limits import implementation_for

    ex = resolve_system(_limited_arm(tmp_path, elbow=""))
    impl = implementation_for(ex, Implementation(1e-3))
    assert np.asarray(impl.force_limit).tolist() == [10.0, np.inf]
    rec = impl.to_dict()
    assert rec["force_limit"] == [10.0, None]  # plain JSON
    assert Implementation.from_dict(rec).to_dict() == rec


# --- --continuous: turning a study file's [implementation] off (issue 21) --------------------------------


def _digital_study(tmp_path):
    import shutil

    from smcjax.systems.loader import package_file

    shutil.copy(package_file("smcjax", "systems/models/two_link_arm.xml"), tmp_path)
    text = open(package_file("smcjax", "systems/models/two_link_arm.toml")).read()
    path = tmp_path / "digital.toml"
    path.write_text(text.replace('name = "two-link-arm"', f'name = "digital-{tmp_path.name}"')
                    + '\n[implementation]\nsample_period = 1e-3\n')
    return str(path)


def test_continuous_turns_a_study_files_implementation_off(tmp_path):
    from smcjax.batch import FixedStep
    from smcjax.cli.implementation_options import implementation_from_args
    from smcjax.cli.parsers import build_parser
    from smcjax.studies.sweep.config import make_setup
    from smcjax.systems import resolve_system
    from smcjax.systems.actuator_limits import CONTINUOUS, implementation_for

    study = _digital_study(tmp_path)
    ex = resolve_system(study)
    assert implementation_for(ex, None).sample_period == 1e-3  # the file's own
    args = build_parser().parse_args(["run", study, "--continuous"])
    assert implementation_from_args(args) == CONTINUOUS and implementation_for(ex, CONTINUOUS) is None
    setup = make_setup(ex, draws=2, t1=0.01, dt=1e-4, implementation=CONTINUOUS)
    assert not isinstance(setup.engine, Sampled) and isinstance(setup.engine, FixedStep)
    assert setup_from_config(setup.config).config == setup.config  # a merge keeps it continuous
    assert isinstance(make_setup(ex, draws=2, t1=0.01, dt=1e-4).engine, Sampled)
    with pytest.raises(ConfigError, match="implementation must be an Implementation, None"):
        implementation_for(ex, "digital")


@pytest.mark.parametrize("flags, match", [
    (["--continuous", "--sample-period", "1e-3"], "--continuous .* contradicts --sample-period"),
    (["--continuous", "--delay", "1e-3", "--force-limit", "5"], "contradicts --delay, --force-limit"),
])
def test_continuous_with_implementation_options_is_refused(flags, match, capsys):
    from smcjax.cli.main import main as cli_main

    with pytest.raises(SystemExit) as exc:
        cli_main(["run", "spherical-pendulum", *flags])
    assert exc.value.code == 2 and re.search(match, capsys.readouterr().err)


def test_sample_rate_refuses_continuous(capsys):
    from smcjax.cli.main import main as cli_main

    with pytest.raises(SystemExit) as exc:
        cli_main(["sample-rate", "spherical-pendulum", "--continuous"])
    assert exc.value.code == 2 and "no continuous mode" in capsys.readouterr().err


# --- build 5: tuning for a rate (issue 21) -----------------------------------------------------------------


@pytest.mark.slow
def test_tuning_for_1khz_against_the_papers_gains(tmp_path):
    """At 1 kHz with 1e-5 m position noise the paper's spherical gains diverge; tuning from a wider
    boundary layer (eps = 1e-2) gives gains that do not.  The held-out "initial" row is where training
    started (eps = 1e-2, which holds at that rate), so the paper's gains are simulated on the same held-out
    draws and set-up here."""
    import jax.numpy as jnp

    from smcjax.studies.tune.evaluation import heldout_settings, tune_and_evaluate
    from smcjax.studies.tune.training import evaluate
    from smcjax.systems import get_example

    impl = Implementation(1e-3, noise={"q": 1e-5})
    rep = tune_and_evaluate("spherical-pendulum", out=str(tmp_path), draws=2, heldout_draws=2, steps=1, lr=0.3,
                            t1=0.5, heldout_sim={"t1": 0.5}, initial_gains={"eps": 1e-2}, implementation=impl,
                            log=lambda *_: None)
    held = rep["heldout"]
    assert held["initial"]["gains"]["eps"] == 1e-2
    assert held["initial"]["diverged_draws"] == 0 and held["tuned"]["diverged_draws"] == 0
    assert np.isfinite(held["tuned"]["metrics"]["loss"])
    assert "--sample-period 0.001 --noise q=1e-05" in rep["run_command"]
    ex = get_example("spherical-pendulum")
    draws = {k: jnp.asarray(v) for k, v in held["params"].items()}
    _, paper = evaluate(ex, "diag-smc", ex.gains["diag-smc"], draws, implementation=impl,
                        **heldout_settings(ex, t1=0.5).simulate_kwargs())
    assert int(np.sum(np.asarray(paper.diverged))) == 2


@pytest.mark.slow
def test_robust_tuning_through_the_sampled_loop(tmp_path):
    """``robust='worst-case'`` with a digital implementation: the inner search, the outer loss and the
    fresh held-out worst case all run the sampled loop."""
    from smcjax.studies.tune.evaluation import tune_and_evaluate

    rep = tune_and_evaluate("spherical-pendulum", out=str(tmp_path), draws=2, heldout_draws=2, steps=1, t1=0.02,
                            heldout_sim={"t1": 0.02}, implementation=Implementation(5e-4), robust="worst-case",
                            inner_steps=1, inner_starts=2, log=lambda *_: None)
    assert rep["training"]["engine"]["engine"] == "sampled"
    wc = rep["heldout"]["worst_case"]
    assert wc["settings"]["implementation"]["sample_period"] == 5e-4
    assert np.isfinite(wc["tuned"]["value"]) and np.isfinite(wc["initial"]["value"])
