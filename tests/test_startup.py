"""Start-up (issue 20): ``smcjax --help`` parses before JAX loads, ``import smcjax`` loads the core only
on first use and never matplotlib, optax, scipy, tqdm or mujoco; the parsers' name lists match the library."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("jax", "matplotlib", "optax", "scipy", "tqdm", "mujoco")


def _modules_after(code: str) -> set[str]:
    probe = code + "\nimport sys\nprint(' '.join(sorted(m for m in sys.modules if '.' not in m)))\n"
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return set(proc.stdout.split()[-1000:])


def test_help_is_answered_before_jax_loads():
    code = ("import contextlib, io\nfrom smcjax.cli import main\n"
            "for argv in (['--help'], ['run', '--help'], ['sweep', '--help'], ['describe', '--help']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try:\n            main(argv)\n        except SystemExit:\n            pass\n")
    loaded = _modules_after(code)
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_import_smcjax_is_lazy_and_never_loads_the_heavy_extras():
    assert "jax" not in _modules_after("import smcjax")
    loaded = _modules_after("import smcjax\nfor name in smcjax.__all__:\n    getattr(smcjax, name)\n")
    assert "jax" in loaded and "diffrax" in loaded
    assert not loaded & {"matplotlib", "optax", "scipy", "tqdm", "mujoco"}, loaded


def test_the_facade_keeps_its_explicit_names():
    import smcjax

    for name in ("simulate", "TrackingProblem", "get_example", "simulate_batch", "MatrixSMC", "ConfigError"):
        assert name in smcjax.__all__ and name in dir(smcjax)
        assert getattr(smcjax, name) is not None
    from smcjax import MatrixSMC
    from smcjax.control.controllers import MatrixSMC as direct
    assert MatrixSMC is direct
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        smcjax.no_such_name  # noqa: B018


def test_parser_name_lists_match_the_library():
    from smcjax.cli import parsers
    from smcjax.closedloop.settings import SOLVERS
    from smcjax.control.controllers import CONTROLLERS
    from smcjax.studies.tune import LOSS_TERMS
    from smcjax.studies.uncertainty import DISTRIBUTIONS
    from smcjax.studies.worst_case_search import WORST_CASE_METRICS
    from smcjax.systems import PAPER_EXAMPLES

    assert parsers.PAPER_SYSTEMS == tuple(PAPER_EXAMPLES)
    assert parsers.CONTROLLER_NAMES == tuple(CONTROLLERS)
    assert parsers.SOLVER_NAMES == tuple(SOLVERS)
    assert parsers.DISTRIBUTION_NAMES == tuple(DISTRIBUTIONS)
    assert parsers.LOSS_TERM_NAMES == tuple(LOSS_TERMS)
    assert parsers.WORST_CASE_METRIC_NAMES == tuple(WORST_CASE_METRICS)
    from smcjax.closedloop.implementation import ANTI_WINDUP_MODES, VELOCITY_MODES
    from smcjax.studies.sample_rate import DEFAULT_FACTOR, DEFAULT_RTOL

    assert parsers.VELOCITY_NAMES == tuple(VELOCITY_MODES)
    assert parsers.ANTI_WINDUP_NAMES == tuple(ANTI_WINDUP_MODES)
    assert (parsers.SAMPLE_RATE_FACTOR, parsers.SAMPLE_RATE_RTOL) == (DEFAULT_FACTOR, DEFAULT_RTOL)


def test_run_help_says_what_it_does_for_any_system(capsys):
    from smcjax.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for part in ("MJCF file", "study file", "package.module:attribute",
                 "mass:BODY", "damping:JOINT", "smcjax describe SYSTEM", "actuator limits"):
        assert part in text, part


def test_problem_checks_compile_once_per_structure(caplog):
    """TrackingProblem's initial checks: one compiled call, reused for other parameter values."""
    import logging

    import jax
    import numpy as np

    from smcjax.errors import ConfigError
    from smcjax.systems import get_example

    ex = get_example("triple-pendulum")
    ex.problem()
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        ex.problem(actual={"m1": 1.3, "m2": 1.7, "m3": 2.9, "g": 9.7})
    assert not [r for r in caplog.records if "initial_values" in r.getMessage()], caplog.text

    class HostOnly(type(ex.problem().nominal)):  # NumPy inside: cannot be traced, so the eager checks run
        def mass_matrix(self, q, t):
            return -np.eye(3) * float(np.asarray(q)[0] ** 0)

    p = ex.problem()
    bad = HostOnly(m1=1.0, m2=2.0, m3=3.0)
    with pytest.raises(ConfigError, match="nominal system: mass_matrix\\(q\\) must be positive definite"):
        type(p)(nominal=bad, actual=p.actual, constraint=p.constraint, q0=p.q0, qd0=p.qd0)
