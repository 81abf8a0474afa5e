"""``smcjax run SYSTEM --controller NAME [--gain KEY=VALUE ...] [--actual KEY=VALUE ...] [--t1 T]
[--dt H] [--json PATH]``: simulate one paper system with one controller."""

from __future__ import annotations

import sys
import time
import warnings

import jax

from smcjax._io import write_json
from smcjax.cli.implementation_options import add_implementation_options, implementation_from_args, sub_step
from smcjax.cli.options import add_problem_options, check_output_file, resolve_run_settings
from smcjax.closedloop.divergence import describe_divergence
from smcjax.closedloop.metrics import design_assumptions
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning
from smcjax.errors import ConfigError


def add_cli(subparsers) -> None:
    """``smcjax run``: its parser and options."""
    p = subparsers.add_parser("run", help="simulate one paper system with one controller")
    add_problem_options(p)
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="cap on the solver's steps (default: t1/dt for a fixed step, 1e7 adaptive); a run "
                        "that reaches it is reported as diverged (status max_steps_reached)")
    p.add_argument("--json", metavar="PATH", default=None, help="write the metrics as JSON (checked before the run)")
    add_implementation_options(p)
    p.set_defaults(func=run_command)


def _fmt(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:.4g}" for x in v) + "]"
    return f"{v:.4g}"


def run_command(args) -> int:
    """``smcjax run``: one closed loop, its metrics printed and optionally written as JSON.

    Every option and the ``--json`` path are checked before the simulation starts.  Exit status
    0, or 1 when the run diverged (:mod:`smcjax.closedloop.divergence`: the solver did not finish,
    a value is NaN/inf, or max|e| left 100 system sizes); the reason is printed and written as
    ``divergence_reason``.  A finished run that violates a design assumption of its controller
    (max‖δq̈‖∞ < Γ, Eq. (21); the mass bounds, Eqs. (29)/(41)) prints a warning naming it.
    """
    check_output_file(args.json, "--json")
    implementation = implementation_from_args(args)
    s = resolve_run_settings(args)
    settings: SolverSettings = s["settings"]
    if implementation is not None:
        implementation.check_dimension(s["problem"].n)
        if getattr(args, "max_steps", None) is not None:
            raise ConfigError("--max-steps has no effect with --sample-period (the sampled loop's steps are fixed)")
        kwargs = dict(t1=settings.t1, dt=sub_step(settings), solver=settings.diffrax_solver(),
                      implementation=implementation)
    else:
        kwargs = settings.simulate_kwargs()
    t_start = time.perf_counter()
    with warnings.catch_warnings():
        if s.get("stability_forced"):  # --force: the guard has already printed its warning
            warnings.simplefilter("ignore", StepStabilityWarning)
        result = jax.block_until_ready(simulate(s["problem"], s["controller"], **kwargs))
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
    diverged = bool(result.diverged)
    assumptions = [] if diverged else design_assumptions(s["problem"], s["controller"], result.metrics,
                                                         result.final_state, settings.t1)
    out = {
        "system": ex.name,
        "controller": s["controller_name"],
        "gains": s["gains"],
        "actual": s["actual"],
        "t1": settings.t1,
        "coordinates": list(ex.coordinates),
        **metrics,
        "diverged": diverged,
        "divergence_reason": result.divergence_reason_name(),
        "assumptions": {a.name: {"equation": a.equation, "held": a.held, "detail": a.detail} for a in assumptions},
        "solver": solver,
        "implementation": None if implementation is None else implementation.to_dict(),
    }
    if implementation is not None:
        out["saturation_fraction"] = [float(x) for x in result.saturation_fraction]
        out["saturation_fraction_any"] = float(result.saturation_fraction_any)
        solver["samples"] = int(result.num_samples)
        solver["sub_step"] = kwargs["dt"]
    _print_summary(ex, s["controller_name"], settings, solver, metrics, wall)
    if implementation is not None:
        im = implementation.to_dict()
        print(f"  sampled: Ts={im['sample_period']:g} s  delay={im['delay']:g} s  samples={solver['samples']}  "
              f"saturated={out['saturation_fraction_any']:.3%} of the samples  (zero-order hold; each period "
              f"integrated with {settings.solver} sub-steps <= {kwargs['dt']:g} s, not the set-up above)")
    if diverged:
        why = describe_divergence(s["problem"], result.metrics, result.divergence_reason, solver["status"])
        print(f"  DIVERGED: {why}; the metrics above are not a result", file=sys.stderr)
    for a in assumptions:
        if not a.held:
            print(f"  warning: design assumption {a.equation} violated: {a.detail}; the controller's "
                  "guarantee does not cover this run", file=sys.stderr)
    if args.json:
        write_json(args.json, out)
        print(f"wrote {args.json}")
    return 1 if diverged else 0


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
