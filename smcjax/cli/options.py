"""Options shared by the subcommands and the rules that turn them into plain settings.

The step/tolerance/solver rules live in :class:`smcjax.closedloop.settings.SolverSettings`; this
module only reads them off the command line (:func:`resolve_run_settings`), parses ``KEY=VALUE``
options (:func:`parse_key_values`), checks output paths before any compute
(:func:`check_output_file`, :func:`check_output_dir`) and runs the step-stability guard.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Sequence

from smcjax.closedloop.settings import SOLVERS as SOLVERS
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.settings import make_solver as make_solver
from smcjax.closedloop.stability import StabilityReport, check_step
from smcjax.control.controllers import CONTROLLERS, make_controller
from smcjax.errors import ConfigError
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet
from smcjax.systems import PAPER_EXAMPLES, get_example


def parse_key_values(pairs: Sequence[str] | None, option: str) -> dict[str, float]:
    """``["b=10", "eps=1e-3"]`` -> ``{"b": 10.0, "eps": 0.001}``.

    A :class:`ConfigError` naming ``option`` for a missing ``=``, a value that is not a finite
    number (``nan``, ``inf``) or a key given twice (``--gain b=20 --gain b=30``).
    """
    out: dict[str, float] = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"{option} expects KEY=VALUE, got {item!r}")
        if key in out:
            raise ConfigError(f"{option} {key} is given twice ({key}={out[key]:g} and {item!r}); give it once")
        try:
            number = float(value)
        except ValueError:
            raise ConfigError(f"{option} {key}: {value!r} is not a number") from None
        if not math.isfinite(number):
            raise ConfigError(f"{option} {key}: must be a finite number, got {value.strip()!r}")
        out[key] = number
    return out


def check_output_file(path: str | None, option: str) -> None:
    """Refuse, before any compute, an output file that cannot be written.

    ``path`` must not be a folder, and its nearest existing parent must be a writable folder
    (missing folders in between are created when the file is written).
    """
    if path is None:
        return
    if os.path.isdir(path):
        raise ConfigError(f"{option} {path}: is a folder; give a file name such as {os.path.join(path, 'out.json')}")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise ConfigError(f"{option} {path}: the file exists and is not writable")
    _check_writable_parent(os.path.dirname(os.path.abspath(path)), path, option)


def check_output_dir(path: str | None, option: str) -> None:
    """Refuse, before any compute, an output folder that is an existing file or cannot be created."""
    if path is None:
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{option} {path}: is an existing file, not a folder")
    if os.path.isdir(path):
        if not os.access(path, os.W_OK | os.X_OK):
            raise ConfigError(f"{option} {path}: the folder is not writable")
        return
    _check_writable_parent(os.path.dirname(os.path.abspath(path)), path, option)


def _check_writable_parent(folder: str, path: str, option: str) -> None:
    while not os.path.exists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise ConfigError(f"{option} {path}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: the folder {folder} is not writable")


#: SolverSettings field -> the command-line option that sets it
_OPTION_OF = {"t1": "--t1", "dt": "--dt", "rtol": "--rtol", "atol": "--atol", "max_steps": "--max-steps"}


def as_option_names(message: str) -> str:
    """A :class:`SolverSettings` message with its field names as options (``dt`` -> ``--dt``)."""
    return re.sub(r"(?<![\w-])(t1|dt|rtol|atol|max_steps)\b", lambda m: _OPTION_OF[m.group(1)], message)


def add_problem_options(p: argparse.ArgumentParser, *, with_controller: bool = True) -> None:
    """Options shared by every subcommand that simulates a paper system."""
    p.add_argument("system", choices=list(PAPER_EXAMPLES), metavar="SYSTEM",
                   help=f"one of: {', '.join(PAPER_EXAMPLES)}")
    if with_controller:
        p.add_argument("--controller", choices=list(CONTROLLERS), metavar="NAME", default=None,
                       help=f"one of: {', '.join(CONTROLLERS)} (default: the paper's for SYSTEM)")
        p.add_argument("--gain", action="append", metavar="KEY=VALUE", default=[],
                       help="override a gain (b, k, eps, gamma, eta, mu_min, mu_max, lambda_max, "
                            "kp, ki, kd, ...); repeatable, each key once")
    p.add_argument("--actual", action="append", metavar="KEY=VALUE", default=[],
                   help="actual-system parameter (spherical: m, g, cd; triple: m1, m2, m3, g)")
    p.add_argument("--t1", type=float, default=None, help="final time in s (default: the paper's)")
    p.add_argument("--dt", type=float, default=None,
                   help="fixed step in s; with --rtol/--atol the adaptive initial step instead "
                        "(default: the paper's set-up, spherical 1e-4 fixed, triple adaptive)")
    p.add_argument("--rtol", type=float, default=None,
                   help="adaptive relative tolerance (give --atol too)")
    p.add_argument("--atol", type=float, default=None,
                   help="adaptive absolute tolerance (give --rtol too)")
    p.add_argument("--solver", default="dopri5",
                   help=f"diffrax solver: {', '.join(SOLVERS)} (default dopri5)")
    p.add_argument("--force", action="store_true",
                   help="run even when the step-stability guard finds a fixed explicit step "
                        "outside the solver's stability region (smcjax.closedloop.stability)")


def resolve_run_settings(args) -> dict:
    """Turn parsed options into plain settings, validated before any compute.

    Returns ``example``, ``problem``, ``controller_name``, ``controller``, ``gains``, ``actual``,
    ``settings`` (the one :class:`SolverSettings`) and ``sim`` (= ``settings.simulate_kwargs()``,
    for callers not yet converted); ``stability_forced`` when ``--force`` overrode the guard.
    """
    ex = get_example(args.system)
    name = getattr(args, "controller", None) or ex.default_controller
    gains = {**ex.gains.get(name, {}), **parse_key_values(getattr(args, "gain", []), "--gain")}
    actual = parse_key_values(args.actual, "--actual")
    try:
        settings = SolverSettings.resolve(ex, t1=args.t1, dt=args.dt, rtol=args.rtol, atol=args.atol,
                                          solver=args.solver, max_steps=getattr(args, "max_steps", None))
    except ConfigError as err:
        raise ConfigError(as_option_names(str(err))) from None
    problem = ex.problem(actual=actual)
    controller = make_controller(name, gains)
    controller.check_dimension(problem.n)
    out = dict(example=ex, problem=problem, controller_name=name, controller=controller,
               gains=gains, actual={**ex.actual_params, **actual}, settings=settings,
               sim=settings.simulate_kwargs())
    stability_guard(args, out)  # refuses (ConfigError, exit 2) an unstable fixed step unless --force
    return out


def stability_guard(args, settings: dict) -> StabilityReport | None:
    """``smcjax run``/``sweep``: refuse (:class:`ConfigError`, exit status 2) an unstable fixed step.

    For ``sweep`` (``args.draws``) the worst case is taken over the uncertainty box of the draws
    (``--spread``/``--dist``/``--actual``); ``--force`` turns the refusal into a warning.
    """
    solver_settings: SolverSettings = settings["settings"]
    if solver_settings.adaptive:
        return None
    ex, controller = settings["example"], settings["controller"]
    bounds = None
    # angle coordinates: M_a(q) changes along the motion, so take the worst case over the torus
    configurations = "angles" if getattr(ex, "unit", None) == "rad" else None
    if getattr(args, "draws", None) is not None:
        spread = parse_key_values(getattr(args, "spread", []), "--spread") or DEFAULT_SPREADS.get(ex.name, {})
        center = {**ex.nominal_params, **parse_key_values(args.actual, "--actual")}
        uset = UncertaintySet(ex.actual_keys, center, spread, getattr(args, "dist", "uniform"))
        bounds = uset.bounds()
        problem = ex.problem(actual=center)
    else:
        problem = settings["problem"]
    report = check_step(problem, controller, solver_settings.dt, solver_settings.diffrax_solver(),
                        bounds=bounds, configurations=configurations)
    if report.stable is False:
        if getattr(args, "force", False):
            print(f"warning: {report.message()} (--force: running anyway)", file=sys.stderr)
            settings["stability_forced"] = True
        else:
            raise ConfigError(report.message() + " Pass --force to run anyway.")
    return report


__all__ = ["SOLVERS", "add_problem_options", "as_option_names", "check_output_dir", "check_output_file", "make_solver",
           "parse_key_values", "resolve_run_settings", "stability_guard"]
