"""Options shared by the subcommands and the rules that turn them into plain settings."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import diffrax

from smcjax.closedloop.stability import StabilityReport, check_step
from smcjax.control.controllers import CONTROLLERS, make_controller
from smcjax.errors import ConfigError
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet
from smcjax.systems import PAPER_EXAMPLES, get_example


def parse_key_values(pairs: Sequence[str] | None, option: str) -> dict[str, float]:
    """``["b=10", "eps=1e-3"]`` -> ``{"b": 10.0, "eps": 0.001}``; a clear error otherwise."""
    out: dict[str, float] = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{option} expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"{option} {key}: {value!r} is not a number") from None
    return out


def add_problem_options(p: argparse.ArgumentParser, *, with_controller: bool = True) -> None:
    """Options shared by every subcommand that simulates a paper system."""
    p.add_argument("system", choices=list(PAPER_EXAMPLES), metavar="SYSTEM",
                   help=f"one of: {', '.join(PAPER_EXAMPLES)}")
    if with_controller:
        p.add_argument("--controller", choices=list(CONTROLLERS), metavar="NAME", default=None,
                       help=f"one of: {', '.join(CONTROLLERS)} (default: the paper's for SYSTEM)")
        p.add_argument("--gain", action="append", metavar="KEY=VALUE", default=[],
                       help="override a gain (b, k, eps, gamma, eta, mu_min, mu_max, lambda_max, "
                            "kp, ki, kd, ...); repeatable")
    p.add_argument("--actual", action="append", metavar="KEY=VALUE", default=[],
                   help="actual-system parameter (spherical: m, g, cd; triple: m1, m2, m3, g)")
    p.add_argument("--t1", type=float, default=None, help="final time in s (default 10)")
    p.add_argument("--dt", type=float, default=None,
                   help="fixed step in s (default: spherical 1e-4 fixed; triple adaptive)")
    p.add_argument("--rtol", type=float, default=None, help="adaptive relative tolerance")
    p.add_argument("--atol", type=float, default=None, help="adaptive absolute tolerance")
    p.add_argument("--solver", default="dopri5",
                   help="diffrax solver: dopri5, tsit5, dopri8, kvaerno5, ... (default dopri5)")
    p.add_argument("--force", action="store_true",
                   help="run even when the step-stability guard finds a fixed explicit step "
                        "outside the solver's stability region (smcjax.closedloop.stability)")


SOLVERS = {
    "dopri5": "Dopri5", "tsit5": "Tsit5", "dopri8": "Dopri8", "bosh3": "Bosh3", "heun": "Heun",
    "euler": "Euler", "kvaerno3": "Kvaerno3", "kvaerno5": "Kvaerno5",
}


def make_solver(name: str):
    """A diffrax solver from its lower-case name (a clear error for an unknown one)."""
    key = name.lower()
    if key not in SOLVERS:
        raise ConfigError(f"unknown solver {name!r}; choose one of: {', '.join(SOLVERS)}")
    return getattr(diffrax, SOLVERS[key])()


def resolve_run_settings(args) -> dict:
    """Turn parsed options into ``(example, problem, controller_name, gains, simulate kwargs)``."""
    ex = get_example(args.system)
    name = getattr(args, "controller", None) or ex.default_controller
    gains = {**ex.gains.get(name, {}), **parse_key_values(getattr(args, "gain", []), "--gain")}
    actual = parse_key_values(args.actual, "--actual")
    problem = ex.problem(actual=actual)
    controller = make_controller(name, gains)
    controller.check_dimension(problem.n)
    t1 = ex.t1 if args.t1 is None else args.t1
    if args.dt is not None and args.dt <= 0:
        raise ConfigError(f"--dt must be > 0, got {args.dt}")
    if args.dt is not None and args.rtol is None:
        sim = dict(dt=args.dt)  # an explicit step means fixed-step integration
    elif args.rtol is not None or args.atol is not None:
        sim = dict(dt=args.dt, rtol=args.rtol or 1e-8, atol=args.atol or 1e-12)
    elif ex.dt is not None:
        sim = dict(dt=ex.dt)
    else:
        sim = dict(dt=None, rtol=ex.rtol, atol=ex.atol)
    sim["t1"] = t1
    sim["solver"] = make_solver(args.solver)
    out = dict(example=ex, problem=problem, controller_name=name, controller=controller,
               gains=gains, actual={**ex.actual_params, **actual}, sim=sim)
    stability_guard(args, out)  # refuses (ValueError, exit 2) an unstable fixed step unless --force
    return out


def stability_guard(args, settings: dict) -> StabilityReport | None:
    """``smcjax run``/``sweep``: refuse (:class:`ConfigError`, exit status 2) an unstable fixed step.

    For ``sweep`` (``args.draws``) the worst case is taken over the uncertainty box of the draws
    (``--spread``/``--dist``/``--actual``); ``--force`` turns the refusal into a warning.
    """

    sim = settings["sim"]
    if "rtol" in sim or sim.get("dt") is None:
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
    report = check_step(problem, controller, sim["dt"], sim["solver"], bounds=bounds,
                        configurations=configurations)
    if report.stable is False:
        if getattr(args, "force", False):
            print(f"warning: {report.message()} (--force: running anyway)", file=sys.stderr)
            settings["stability_forced"] = True
        else:
            raise ConfigError(report.message() + " Pass --force to run anyway.")
    return report


__all__ = ["SOLVERS", "add_problem_options", "make_solver", "parse_key_values",
           "resolve_run_settings", "stability_guard"]
