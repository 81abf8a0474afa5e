"""What a sweep reports: the paper's assumptions per draw, the metadata and ``summary.json``.

Per draw, besides the metrics of ``smcjax run``:

* ‖δq̈‖∞ < Γ (Eq. (21)), with max_t ‖δq̈(t)‖∞ over the accepted solver steps (Eq. (20));
* diagonal controllers (sign / boundary-layer / diagonal / super-twisting SMC):
  μ_m < 1/μ_i < μ_M (Eq. (29)) and M_a diagonal (Eq. (27));
* the matrix controller: ‖M_a‖₂ < λ_M (Eq. (41));

the mass conditions are evaluated at the actual system's state at t₀ and at t₁ (the only states
kept per draw; exact for the spherical pendulum, whose M_a = m_a I is constant).  The statistics
over draws are those of :mod:`smcjax.studies.stats`.
"""

from __future__ import annotations

import importlib.metadata as md
import platform
from collections.abc import Mapping

import jax
import numpy as np

from smcjax._version import __version__
from smcjax.closedloop.divergence import DIVERGENCE_REASONS
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.closedloop.simulate import STATUS_NAMES
from smcjax.control.controllers import controller_gain_keys
from smcjax.studies.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    clopper_pearson,
    fraction_with_interval,
    summarize,
)
from smcjax.studies.sweep.config import FORMAT, SweepSetup

#: relative size of the off-diagonal entries of M_a below which M_a counts as diagonal (Eq. (27))
DIAGONAL_TOL = 1e-12
#: per-draw arrays besides the metrics (name -> (unit, description))
EXTRA_INFO: dict[str, tuple[str, str]] = {
    "draw_index": ("-", "index i of the draw (its random stream is fold_in(key(seed), i))"),
    "diverged": ("bool", "check_divergence: solver failed, a metric/state is NaN or inf, or max|e| > 100 "
                         "system sizes (smcjax.closedloop.divergence)"),
    "divergence_reason": ("-", "index into DIVERGENCE_REASONS (none, solver, nonfinite, error_bound)"),
    "nonfinite": ("bool", "some metric is NaN or inf"),
    "status": ("-", "solver status, index into metadata['status_names'] (0 = successful, 14 = diverged)"),
    "num_steps": ("-", "solver steps taken"),
    "mass_inv_diag_min": ("1/mass unit", "min over {t0, t1} of 1/μ_i, μ_i = (M_a)_ii (Eq. (29))"),
    "mass_inv_diag_max": ("1/mass unit", "max over {t0, t1} of 1/μ_i (Eq. (29))"),
    "mass_norm2": ("mass unit", "max over {t0, t1} of ‖M_a‖₂ (Eq. (41))"),
    "mass_offdiag_rel": ("-", "max over {t0, t1} of max_ij≠ |M_a,ij| / max_i |M_a,ii|"),
    "assume_gamma": ("bool", "max_t ‖δq̈‖∞ < Γ over accepted steps (Eq. (21))"),
    "assume_mass": ("bool", "Eq. (29) and M_a diagonal (diagonal SMCs) or Eq. (41) (matrix SMC), "
                            "at t0 and t1"),
    "assumptions_held": ("bool", "assume_gamma and assume_mass and not diverged"),
}
#: how the intervals of ``summary.json`` are computed (:mod:`smcjax.studies.stats`)
CONFIDENCE_NOTE = {
    "level": CONFIDENCE,
    "fractions": "exact two-sided Clopper-Pearson interval ('ci95': [lower, upper]) of count/draws, "
                 "for fraction_diverged (fraction_diverged_ci95), every assumption fraction and every --tol fraction",
    "quantiles": f"percentile bootstrap of q99 and cvar95 ('q99_ci95', 'cvar95_ci95') over the valid "
                 f"draws: B = {BOOTSTRAP_RESAMPLES} resamples with replacement, numpy PCG64 seeded "
                 f"{BOOTSTRAP_SEED} (deterministic), the 2.5 % and 97.5 % quantiles of the B values",
    "std": "std: population (ddof=0); std_ddof1: sample (ddof=1)",
}
PARAM_UNITS = {"m": "kg", "m1": "kg", "m2": "kg", "m3": "kg", "g": "m/s^2", "cd": "-",
               # drawn implementation parameters (issue 21)
               "delay": "s", "force_limit": "force units", "noise:q": "coordinate units",
               "noise:qd": "coordinate units/s"}
#: the unit of each metric of METRIC_INFO; "{u}" is the system's coordinate unit (``example.unit``:
#: m for the spherical pendulum, rad for the triple); e and u are the tracking error of Eq. (17)
#: and the control (a generalised acceleration), δq̈ of Eq. (20) an acceleration
METRIC_UNITS: dict[str, str] = {
    "max_abs_error": "{u}", "max_abs_error_rate": "{u}/s", "control_cost": "{u}/s", "max_abs_control": "{u}/s^2",
    "total_variation": "{u}/s^2", "integral_squared_error": "{u}^2 s", "final_abs_error": "{u}",
    "max_uncertainty_inf_norm": "{u}/s^2", "final_constraint_residual": "the constraint's own unit",
    "adapted_gain_max": "{u}/s^2 (adaptive-diag-smc; mass x {u}/s^2 for adaptive-matrix-smc)",
    "adapted_gain_final": "{u}/s^2 (adaptive-diag-smc; mass x {u}/s^2 for adaptive-matrix-smc)",
}


def metric_unit(name: str, coordinate_unit: str) -> str:
    """The unit of metric ``name`` for a system whose coordinates are in ``coordinate_unit``."""
    return METRIC_UNITS[name].format(u=coordinate_unit)


def assumption_flags(arrays: Mapping[str, np.ndarray], controller: str, gains: Mapping) -> dict:
    """Per-draw flags of the paper's assumptions for this controller (empty for none / PID).

    ``assume_gamma``: max‖δq̈‖∞ < Γ (Eq. (21)); ``assume_mass``: μ_m < 1/μ_i < μ_M with M_a
    diagonal (Eqs. (27), (29)) or ‖M_a‖₂ < λ_M (Eq. (41)); ``assumptions_held``: all and not diverged.
    """
    keys = set(controller_gain_keys(controller))
    g = {k: np.asarray(v, dtype=float) for k, v in gains.items()}
    out = {}
    if "gamma" in keys:
        out["assume_gamma"] = arrays["max_uncertainty_inf_norm"] < np.min(g["gamma"])
    if {"mu_min", "mu_max"} <= keys:
        inside = (g["mu_min"] < arrays["mass_inv_diag_min"]) & (arrays["mass_inv_diag_max"] < g["mu_max"])
        out["assume_mass"] = np.all(inside, axis=1) & (arrays["mass_offdiag_rel"] <= DIAGONAL_TOL)
    elif "lambda_max" in keys:
        out["assume_mass"] = arrays["mass_norm2"] < np.min(g["lambda_max"])
    if out:
        held = ~np.asarray(arrays["diverged"], dtype=bool)
        for v in out.values():
            held = held & v
        out["assumptions_held"] = held
    return out


def component_labels(metadata: Mapping) -> dict[str, list[str]]:
    return {k: v["components"] for k, v in metadata["arrays"].items() if "components" in v}


def _metric_entry(ex, k: str, v: np.ndarray) -> dict:
    description, per_coord = METRIC_INFO[k]
    if per_coord:
        components = list(ex.coordinates)
    elif v.ndim == 2:
        components = [f"phi{i + 1}" for i in range(v.shape[1])]
    else:
        components = [k]
    return {"description": description, "unit": metric_unit(k, ex.unit), "components": components,
            "coordinate_unit": ex.unit}


def array_info(ex, arrays: Mapping[str, np.ndarray]) -> dict:
    """Shape, dtype, unit, description (and components) of every per-draw array."""
    info = {}
    for k, v in arrays.items():
        entry = {"shape": list(v.shape), "dtype": str(v.dtype)}
        if k in METRIC_INFO:
            entry.update(_metric_entry(ex, k, v))
        elif k.startswith("param_"):
            entry["description"] = f"actual-system parameter {k[6:]}"
            entry["unit"] = PARAM_UNITS.get(k[6:], "-")
        elif k in EXTRA_INFO:
            entry["unit"], entry["description"] = EXTRA_INFO[k]
            if k.startswith("mass_inv_diag"):
                entry["components"] = list(ex.coordinates)
        info[k] = entry
    return info


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("smcjax", "jax", "jaxlib", "diffrax", "equinox", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            if pkg == "smcjax":
                out[pkg] = __version__
    return out


def sweep_metadata(setup: SweepSetup, arrays: Mapping[str, np.ndarray], *, complete: bool,
                   timing: dict, resume: dict) -> dict:
    """The content of ``metadata.json`` (also inside ``results.npz``)."""
    return {
        "format": FORMAT,
        "config": setup.config,
        "config_sha256": setup.config_sha256,
        "complete": complete,
        "status_names": list(STATUS_NAMES),
        "arrays": array_info(setup.example, arrays),
        "versions": package_versions(),
        "platform": {"machine": platform.machine(), "system": platform.system(),
                     "jax_backend": jax.default_backend(), "process_count": jax.process_count()},
        "timing": timing,
        "resume": resume,
    }


def _reason_counts(arrays: Mapping[str, np.ndarray]) -> dict[str, int]:
    """Diverged draws per reason of :func:`smcjax.closedloop.divergence.check_divergence`."""
    if "divergence_reason" not in arrays:
        return {}
    r = np.asarray(arrays["divergence_reason"], dtype=np.int64)
    counts = np.bincount(r, minlength=len(DIVERGENCE_REASONS))
    return {DIVERGENCE_REASONS[i]: int(c) for i, c in enumerate(counts) if c and i > 0}


def summarize_sweep(arrays: Mapping[str, np.ndarray], metadata: Mapping,
                    tolerances: Mapping[str, float] | None = None) -> dict:
    """The content of ``summary.json`` (see :mod:`smcjax.studies.stats` for the statistics)."""
    diverged = np.asarray(arrays["diverged"], dtype=bool)
    n = int(diverged.size)
    valid = ~diverged
    s = summarize(arrays, list(METRIC_INFO), valid=valid, labels=component_labels(metadata),
                  tolerances=tolerances)
    status_names = metadata["status_names"]
    counts = np.bincount(np.asarray(arrays["status"], dtype=np.int64), minlength=len(status_names))
    assumptions = {}
    for k in ("assume_gamma", "assume_mass", "assumptions_held"):
        if k in arrays:
            assumptions[k] = {**fraction_with_interval(arrays[k]), "statement": EXTRA_INFO[k][1]}
    cfg = metadata["config"]
    return {
        "system": cfg["system"], "controller": cfg["controller"], "gains": cfg["gains"],
        "uncertainty": cfg["uncertainty"], "seed": cfg["seed"], "draws": n,
        "valid_draws": int(valid.sum()), "diverged_draws": int(diverged.sum()),
        "fraction_diverged": float(diverged.mean()) if n else float("nan"),
        "fraction_diverged_ci95": list(clopper_pearson(int(diverged.sum()), n)),
        "nonfinite_draws": int(np.sum(arrays["nonfinite"])),
        "status_counts": {status_names[i]: int(c) for i, c in enumerate(counts) if c},
        "divergence_reasons": _reason_counts(arrays),
        "statistics_over": "valid (non-diverged) draws; std is the population std (ddof=0), std_ddof1 "
                           "the sample std (ddof=1); cvar95 = mean of the values >= q95",
        "confidence": CONFIDENCE_NOTE,
        "assumptions": assumptions or None,
        "assumptions_note": None if assumptions else
        f"controller {cfg['controller']!r} makes no assumption of the paper's form",
        "metrics": s["metrics"],
        "within_tolerance": s["within_tolerance"],
        "tolerance_rule": "max over components of |metric| <= tol; diverged draws count as outside",
        "timing": metadata.get("timing"),
    }


def _ci(v) -> str:
    """`` [lower, upper]`` of a ``ci95`` entry ('' when absent, e.g. a summary written before it existed)."""
    ci = v.get("ci95") if isinstance(v, Mapping) else None
    return "" if not ci or ci[0] is None else f"  95 % CI [{ci[0]:.4f}, {ci[1]:.4f}]"


def print_summary(summary: dict, wall: float | None = None) -> None:
    """Print a sweep's summary: draws, divergences, timing, metric quantiles with their bootstrap
    intervals, assumption and tolerance fractions with their Clopper–Pearson intervals."""
    t = summary.get("timing") or {}
    print(f"{summary['system']} / {summary['controller']}: {summary['draws']} draws, "
          f"{summary['diverged_draws']} diverged, status {summary['status_counts']}")
    if t.get("draws_per_s"):
        print(f"  compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s "
              f"({t['draws_per_s']:.2f} draws/s on {len(t['devices'])} device(s))"
              + (f", wall {wall:.1f} s" if wall else ""))
    print(f"  {'metric (max over coords)':<28}{'q50':>11}{'q95':>11}{'q99':>11}{'max':>11}{'cvar95':>11}"
          f"   95 % bootstrap CI of q99 | cvar95")
    for k in ("max_abs_error", "final_abs_error", "control_cost", "max_abs_control",
              "total_variation", "max_uncertainty_inf_norm", "adapted_gain_max", "adapted_gain_final"):
        if k not in summary["metrics"]:  # a summary written before the metric existed
            continue
        m = summary["metrics"][k]
        d = m.get("max_over_components") or {s: v[0] for s, v in m["per_component"].items()}
        cis = [d.get(f"{s}_ci95") for s in ("q99", "cvar95")]
        ci_text = "" if None in cis or None in cis[0] + cis[1] else \
            f"   [{cis[0][0]:.3g}, {cis[0][1]:.3g}] | [{cis[1][0]:.3g}, {cis[1][1]:.3g}]"
        print(f"  {k:<28}" + "".join(f"{d[s]:>11.3g}" for s in ("q50", "q95", "q99", "max", "cvar95"))
              + ci_text)
    print(f"  fraction diverged {summary['fraction_diverged']:.4f}"
          + _ci({"ci95": summary.get("fraction_diverged_ci95")}))
    for k, v in (summary.get("assumptions") or {}).items():
        print(f"  fraction {k:<20} {v['fraction']:.4f}{_ci(v)}   ({v['statement']})")
    for k, v in summary["within_tolerance"].items():
        print(f"  fraction {k} <= {v['tol']:g}: {v['fraction']:.4f}{_ci(v)}")
    if summary.get("confidence"):
        print("  (fractions: exact Clopper-Pearson; q99/cvar95: percentile bootstrap, "
              f"B = {BOOTSTRAP_RESAMPLES}, seed {BOOTSTRAP_SEED}; std: ddof=0, std_ddof1: ddof=1)")


__all__ = ["CONFIDENCE_NOTE", "DIAGONAL_TOL", "EXTRA_INFO", "METRIC_UNITS", "PARAM_UNITS", "array_info",
           "assumption_flags", "component_labels", "metric_unit", "package_versions", "print_summary",
           "summarize_sweep", "sweep_metadata"]
