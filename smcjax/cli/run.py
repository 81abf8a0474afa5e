"""``smcjax run SYSTEM --controller NAME [--gain KEY=VALUE ...] [--actual KEY=VALUE ...] [--t1 T]
[--dt H] [--json PATH]``: simulate one closed loop (a paper system, an MJCF robot, a study file or
``module:attribute``) with one controller.

Every printed and written metric carries its unit (:func:`metric_units`): u is the compensator's
acceleration-level input of Eq. (15) (Q^u = M u), so ``max_abs_control`` is in rad/s² or m/s²; for an
MJCF robot whose model limits its actuators (``ctrlrange`` × ``gear``, ``forcerange``,
``actuatorfrcrange``) the generalised control force Q^c + Q^u is also reported, in N·m or N, as
``max_abs_control_force`` (at :data:`FORCE_SAMPLES` saved points), with a warning where it exceeds
the model's limit.
"""

from __future__ import annotations

import sys
import time
import warnings

import jax
import numpy as np

from smcjax._io import write_json
from smcjax.cli.implementation_options import implementation_from_args, sub_step
from smcjax.cli.options import check_output_file, resolve_run_settings
from smcjax.closedloop.divergence import describe_divergence
from smcjax.closedloop.metrics import design_assumptions
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.simulate import simulate
from smcjax.closedloop.stability import StepStabilityWarning
from smcjax.errors import ConfigError
from smcjax.systems.actuator_limits import describe_force_limit, force_limit_report, implementation_for

#: saved points at which the control force is compared with the model's actuator limits
FORCE_SAMPLES: int = 401
#: unit of each metric given the coordinate unit U (METRIC_INFO's descriptions)
_METRIC_UNIT = {"max_abs_error": "{u}", "max_abs_error_rate": "{u}/s", "control_cost": "{u}/s",
                "max_abs_control": "{u}/s²", "total_variation": "{u}/s²", "integral_squared_error": "{u}² s",
                "final_abs_error": "{u}"}


def coordinate_units(ex) -> list[str]:
    """The unit of each generalised coordinate (rad or m; '' where the example does not say)."""
    system = getattr(ex, "system", None)
    if system is not None and hasattr(system, "joint_table"):
        return [j["unit"] for j in system.joint_table()]
    return [ex.unit or ""] * len(ex.coordinates)


def metric_units(ex) -> dict[str, list[str]]:
    """Per metric, the unit of each coordinate's entry (``max_abs_control``: rad/s² or m/s²)."""
    units = coordinate_units(ex)
    return {k: [f.format(u=u or "(coordinate unit)") for u in units] for k, f in _METRIC_UNIT.items()}


def force_units(ex) -> list[str]:
    """N·m for a rad coordinate, N for an m coordinate (the generalised force Q^c + Q^u)."""
    return ["N·m" if u == "rad" else "N" if u == "m" else "(force unit)" for u in coordinate_units(ex)]


def actuator_limits(ex) -> np.ndarray | None:
    """The model's per-joint force limit (inf: unlimited), or None when no joint is limited."""
    system = getattr(ex, "system", None)
    if system is None or not hasattr(system, "force_limits"):
        return None
    limits = system.force_limits()
    return limits if np.any(np.isfinite(limits)) else None


def _force_check(ex, result, limits) -> dict:
    """max_t |Q^c + Q^u| per joint over the saved points, against the model's limits."""
    force = np.max(np.abs(np.asarray(result.trajectory.Qc) + np.asarray(result.trajectory.Qu)), axis=0)
    over = [i for i, (f, lim) in enumerate(zip(force, limits, strict=True)) if f > lim]
    return {"max_abs_control_force": force.tolist(), "force_units": force_units(ex),
            "force_limits": [None if not np.isfinite(x) else float(x) for x in limits],
            "force_samples": FORCE_SAMPLES, "exceeded": [ex.coordinates[i] for i in over]}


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
    ex = s["example"]
    limits = actuator_limits(ex)
    implementation = implementation_for(ex, implementation)  # + the model's actuator limits
    if implementation is not None:
        implementation.check_dimension(s["problem"].n)
        if getattr(args, "max_steps", None) is not None:
            raise ConfigError("--max-steps has no effect with --sample-period (the sampled loop's steps are fixed)")
        kwargs = dict(t1=settings.t1, dt=sub_step(settings), solver=settings.diffrax_solver(),
                      implementation=implementation)
        limits = None  # the sampled loop saves no trajectory (its own force limit is --force-limit)
    else:
        kwargs = settings.simulate_kwargs()
        if limits is not None:  # the force Q^c + Q^u is compared with the model's actuator limits
            kwargs["save_ts"] = np.linspace(s["problem"].t0, settings.t1, FORCE_SAMPLES)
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
    diverged = bool(result.diverged)
    forces = _force_check(ex, result, limits) if limits is not None else None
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
        "units": metric_units(ex),
        **(forces or {}),
        "diverged": diverged,
        "divergence_reason": result.divergence_reason_name(),
        "assumptions": {a.name: {"equation": a.equation, "held": a.held, "detail": a.detail} for a in assumptions},
        "solver": solver,
        "implementation": None if implementation is None else implementation.to_dict(),
        "force_limit": force_limit_report(ex, implementation),
    }
    if implementation is not None:
        out["saturation_fraction"] = [float(x) for x in result.saturation_fraction]
        out["saturation_fraction_any"] = float(result.saturation_fraction_any)
        solver["samples"] = int(result.num_samples)
        solver["sub_step"] = kwargs["dt"]
    _print_summary(ex, s["controller_name"], settings, solver, metrics, wall)
    if forces is not None:
        print(f"  {'max_abs_control_force':<26} ({','.join(ex.coordinates)}) {_fmt(forces['max_abs_control_force'])}"
              f"  [{', '.join(forces['force_units'])}]  (Q^c + Q^u; model limits "
              f"{_fmt([np.inf if x is None else x for x in forces['force_limits']])})")
        if forces["exceeded"]:
            print(f"  warning: the control force exceeds the model's actuator limit (ctrlrange × gear, forcerange) "
                  f"on {', '.join(forces['exceeded'])}; the model's actuators cannot apply it (smcjax does not "
                  f"clip the force)", file=sys.stderr)
    if implementation is not None:
        im = implementation.to_dict()
        print(f"  sampled: Ts={im['sample_period']:g} s  delay={im['delay']:g} s  samples={solver['samples']}  "
              f"saturated={out['saturation_fraction_any']:.3%} of the samples  (zero-order hold; each period "
              f"integrated with {settings.solver} sub-steps <= {kwargs['dt']:g} s, not the set-up above)")
    if implementation is not None or out["force_limit"]["model"] is not None:
        print(f"  {describe_force_limit(out['force_limit'])}")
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
    units = metric_units(ex)
    for key in ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
                "total_variation"):
        unit = units[key][0] if len(set(units[key])) == 1 else ", ".join(units[key])
        print(f"  {key:<26} ({coords}) {_fmt(metrics[key])}  [{unit}]")
    print(f"  {'max_uncertainty_inf_norm':<26} {_fmt(metrics['max_uncertainty_inf_norm'])}  "
          f"[{', '.join(sorted(set(units['max_abs_control'])))}]  (Γ estimate, Eq. (20))")
    print(f"  {'final_constraint_residual':<26} {_fmt(metrics['final_constraint_residual'])}")
    if controller_name.startswith("adaptive-"):
        print(f"  {'adapted_gain_max/final':<26} {_fmt(metrics['adapted_gain_max'])} / "
              f"{_fmt(metrics['adapted_gain_final'])}  (Γ̂ on s, issue 23)")
