"""``smcjax run SYSTEM --controller NAME [--gain KEY=VALUE ...] [--actual KEY=VALUE ...] [--t1 T]
[--dt H] [--json PATH]``: simulate one paper system with one controller."""

from __future__ import annotations

import sys
import time
import warnings

import jax

from smcjax._io import write_json
from smcjax.cli.options import add_problem_options, resolve_run_settings
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("run", help="simulate one paper system with one controller")
    add_problem_options(p)
    p.add_argument("--json", metavar="PATH", default=None, help="write the metrics as JSON")
    p.set_defaults(func=run_command)


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def run_command(args) -> int:
    """``smcjax run``: one closed loop, its metrics printed and optionally written as JSON."""
    s = resolve_run_settings(args)
    sim = s["sim"]
    t_start = time.perf_counter()
    with warnings.catch_warnings():
        if s.get("stability_forced"):  # --force: the guard has already printed its warning
            warnings.simplefilter("ignore", StepStabilityWarning)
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
