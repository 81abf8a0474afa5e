"""The digital implementation in the studies (issue 21): one more engine value (``Sampled``), chosen by
``select_engine``, recorded in the hashed ``sweep.json``, reused by sweeps and tuning.

Small set-ups (spherical pendulum, 20 ms, Ts = 0.5 ms): the numbers of the sampled loop itself are
checked against the NumPy reference in tests/test_sampled.py.
"""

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
    for bad, match in (("delay = 1e-3\n", "give sample_period"), ("sample_period = 1e-3\nlag = 1\n", "unknown key"),
                       ("sample_period = -1.0\n", r"\[implementation\].*sample_period")):
        path = tmp_path / "bad.toml"
        path.write_text(text + "\n[implementation]\n" + bad)
        with pytest.raises(ConfigError, match=match):
            resolve_system(str(path))
