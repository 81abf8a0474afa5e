"""``smcjax run SYSTEM --controller NAME [--gain KEY=VALUE ...] [--actual KEY=VALUE ...] [--t1 T]
[--dt H] [--json PATH]``: simulate one paper system with one controller."""

from __future__ import annotations

import sys
import time
import warnings

import jax

from smcjax._io import write_json
from smcjax.cli.options import add_problem_options, check_output_file, resolve_run_settings
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning


def add_cli(subparsers) -> None:
    """``smcjax run``: its parser and options."""
    p = subparsers.add_parser("run", help="simulate one paper system with one controller")
    add_problem_options(p)
    p.add_argument("--json", metavar="PATH", default=None, help="write the metrics as JSON (checked before the run)")
    p.set_defaults(func=run_command)


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def run_command(args) -> int:
    """``smcjax run``: one closed loop, its metrics printed and optionally written as JSON.

    Every option and the ``--json`` path are checked before the simulation starts.  Exit status
    0, or 1 when the run diverged or did not finish.
    """
    check_output_file(args.json, "--json")
    s = resolve_run_settings(args)
    settings: SolverSettings = s["settings"]
    t_start = time.perf_counter()
    with warnings.catch_warnings():
        if s.get("stability_forced"):  # --force: the guard has already printed its warning
            warnings.simplefilter("ignore", StepStabilityWarning)
        result = jax.block_until_ready(simulate(s["problem"], s["controller"], **settings.simulate_kwargs()))
    wall = time.perf_counter() - t_start
    metrics = result.metrics.to_dict()
    solver = {
        **settings.to_dict(),  # t1, dt, rtol, atol, solver (lower-case name), max_steps
        "name": type(settings.diffrax_solver()).__name__,
        "adaptive": settings.adaptive,
        "steps": int(result.num_steps),
        "accepted_steps": int(result.num_accepted_steps),
        "rejected_steps": int(result.num_rejected_steps),
        "status": result.status_name(),
        "wall_time_s": wall,
    }
    ex = s["example"]
    out = {
        "system": ex.name,
        "controller": s["controller_name"],
        "gains": s["gains"],
        "actual": s["actual"],
        "t1": settings.t1,
        "coordinates": list(ex.coordinates),
        **metrics,
        "diverged": bool(result.diverged),
        "solver": solver,
    }
    _print_summary(ex, s["controller_name"], settings, solver, metrics, wall)
    if result.diverged:
        print("  WARNING: the run diverged or did not finish (see solver.status)", file=sys.stderr)
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 1 if result.diverged else 0


def _print_summary(ex, controller_name: str, settings: SolverSettings, solver: dict, metrics: dict,
                   wall: float) -> None:
    print(f"{ex.name} / {controller_name}  t1={settings.t1:g} s  {settings.describe()}"
          f"  steps={solver['steps']}  status={solver['status']}  ({wall:.1f} s incl. compile)")
    coords = ",".join(ex.coordinates)
    for key in ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
                "total_variation"):
        print(f"  {key:<26} ({coords}) {_fmt(metrics[key])}")
    print(f"  {'max_uncertainty_inf_norm':<26} {_fmt(metrics['max_uncertainty_inf_norm'])}   (Γ estimate, Eq. (20))")
    print(f"  {'final_constraint_residual':<26} {_fmt(metrics['final_constraint_residual'])}")
