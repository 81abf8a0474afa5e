"""The ``smcjax`` command.

``smcjax run SYSTEM --controller NAME [--gain KEY=VALUE ...] [--actual KEY=VALUE ...] [--t1 T]
[--dt H] [--json PATH]`` simulates one paper system; other subcommands live in their modules and
register here through ``add_cli``/``run_cli``.  Numerics are float64.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence

#: Modules that contribute a subcommand: each defines ``add_cli(subparsers)`` and sets
#: ``func`` on its parser (``func(args) -> int``).
SUBCOMMAND_MODULES: tuple[str, ...] = ("smcjax.sweep", "smcjax.reproduce", "smcjax.tune")


def parse_key_values(pairs: Sequence[str] | None, option: str) -> dict[str, float]:
    """``["b=10", "eps=1e-3"]`` -> ``{"b": 10.0, "eps": 0.001}``; a clear error otherwise."""
    out: dict[str, float] = {}
    for item in pairs or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{option} expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise ValueError(f"{option} {key}: {value!r} is not a number") from None
    return out


def add_problem_options(p: argparse.ArgumentParser, *, with_controller: bool = True) -> None:
    """Options shared by every subcommand that simulates a paper system."""
    from smcjax.controllers import CONTROLLERS
    from smcjax.systems import PAPER_EXAMPLES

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
                        "outside the solver's stability region (smcjax.stability)")


SOLVERS = {
    "dopri5": "Dopri5", "tsit5": "Tsit5", "dopri8": "Dopri8", "bosh3": "Bosh3", "heun": "Heun",
    "euler": "Euler", "kvaerno3": "Kvaerno3", "kvaerno5": "Kvaerno5",
}


def make_solver(name: str):
    """A diffrax solver from its lower-case name (a clear error for an unknown one)."""
    import diffrax

    key = name.lower()
    if key not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose one of: {', '.join(SOLVERS)}")
    return getattr(diffrax, SOLVERS[key])()


def resolve_run_settings(args) -> dict:
    """Turn parsed options into ``(example, problem, controller_name, gains, simulate kwargs)``."""
    from smcjax.controllers import make_controller
    from smcjax.systems import get_example

    ex = get_example(args.system)
    name = getattr(args, "controller", None) or ex.default_controller
    gains = {**ex.gains.get(name, {}), **parse_key_values(getattr(args, "gain", []), "--gain")}
    actual = parse_key_values(args.actual, "--actual")
    problem = ex.problem(actual=actual)
    controller = make_controller(name, gains)
    controller.check_dimension(problem.n)
    t1 = ex.t1 if args.t1 is None else args.t1
    if args.dt is not None and args.dt <= 0:
        raise ValueError(f"--dt must be > 0, got {args.dt}")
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
    from smcjax.stability import cli_guard

    cli_guard(args, out)  # refuses (ValueError, exit 2) an unstable fixed step unless --force
    return out


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def _run(args) -> int:
    import jax

    from smcjax.simulate import simulate

    s = resolve_run_settings(args)
    sim = s["sim"]
    t_start = time.perf_counter()
    result = jax.block_until_ready(simulate(s["problem"], s["controller"], **sim))
    wall = time.perf_counter() - t_start
    metrics = result.metrics.to_dict()
    solver = {
        "name": type(sim["solver"]).__name__,
        "steps": int(result.num_steps),
        "accepted_steps": int(result.num_accepted_steps),
        "rejected_steps": int(result.num_rejected_steps),
        "status": result.status_name(),
        "dt": sim.get("dt"),
        "rtol": sim.get("rtol"),
        "atol": sim.get("atol"),
        "wall_time_s": wall,
    }
    ex = s["example"]
    out = {
        "system": ex.name,
        "controller": s["controller_name"],
        "gains": s["gains"],
        "actual": s["actual"],
        "t1": sim["t1"],
        "coordinates": list(ex.coordinates),
        **metrics,
        "diverged": bool(result.diverged),
        "solver": solver,
    }
    stepping = f"dt={sim['dt']}" if "rtol" not in sim else f"rtol={sim['rtol']:g} atol={sim['atol']:g}"
    print(f"{ex.name} / {s['controller_name']}  t1={sim['t1']} s  {solver['name']} {stepping}"
          f"  steps={solver['steps']}  status={solver['status']}  ({wall:.1f} s incl. compile)")
    coords = ",".join(ex.coordinates)
    for key in ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
                "total_variation"):
        print(f"  {key:<26} ({coords}) {_fmt(metrics[key])}")
    print(f"  {'max_uncertainty_inf_norm':<26} {_fmt(metrics['max_uncertainty_inf_norm'])}   (Γ estimate, Eq. (20))")
    print(f"  {'final_constraint_residual':<26} {_fmt(metrics['final_constraint_residual'])}")
    if result.diverged:
        print("  WARNING: the run diverged or did not finish (see solver.status)", file=sys.stderr)
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 1 if result.diverged else 0


def write_json(path: str, obj) -> None:
    """Write JSON atomically (tmp file + rename); NaN/inf become null."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(clean(obj), f, indent=2)
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="smcjax",
        description="FECM reference control + continuous sliding-mode compensators (Cho et al. 2018)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("run", help="simulate one paper system with one controller")
    add_problem_options(p)
    p.add_argument("--json", metavar="PATH", default=None, help="write the metrics as JSON")
    p.set_defaults(func=_run)
    for mod in SUBCOMMAND_MODULES:
        importlib.import_module(mod).add_cli(sub)
    return parser


def enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    enable_x64()
    try:
        return int(args.func(args) or 0)
    except ValueError as err:
        parser.exit(2, f"smcjax {args.command}: error: {err}\n")


if __name__ == "__main__":
    sys.exit(main())
