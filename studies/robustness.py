"""The paper's controllers side by side over the same uncertain draws, for each paper system.

    python studies/robustness.py [--draws N] [--t1 T] [--dt H] [--systems NAME ...]
        [--controllers NAME ...] [--seed S] [--chunk K] [--trajectories N] [--out DIR] [--resume]

The paper compares PID (Eq. (57)), sign SMC (Eq. (30)), the continuous diagonal SMC
(Eqs. (34)/(38)) and, for the triple pendulum, the matrix SMC (Eqs. (42)/(47)) on *one* actual
draw (Sects. 4.1, 4.2).  This study makes the same comparison over the uncertainty set
(:data:`smcjax.studies.uncertainty.DEFAULT_SPREADS`: ±20 % m, ±10 % g, ±25 % C_D for the spherical
pendulum; the paper's ±10 % masses and ±5 % g for the triple pendulum), adding the
boundary-layer and super-twisting baselines.  Every controller of a system sees the *same*
draws (same seed, same uncertainty set; checked).  Each sweep is resumable (``--resume``).

Writes ``DIR/SYSTEM/CONTROLLER/`` (a full sweep folder with figures), ``DIR/table.md``,
``DIR/table.csv``, ``DIR/results.json`` and ``DIR/SYSTEM_comparison.png``.

Sizes: the defaults (``--draws 200 --t1 10``) are what a 2-core CPU finishes in reasonable time
for the spherical pendulum (fixed DP5, h = 1e-4: ~24 ms per 10-s draw on 2 quiet cores).  The
triple pendulum runs adaptive (the paper's rtol 1e-8 / atol 1e-12) on the per-draw kernel, which
picks Rodas5P for the stiff continuous SMCs (matrix-smc: 10,000 draws x 10 s in ~3 min) and
Dopri5 for PID.  Sign SMC and super-twisting have no linear rate bound; on the adaptive explicit
pair their switching u makes the step collapse (super-twisting: ``dt_min_reached`` on every
draw; sign SMC: > 800 s for 32 draws x 0.2 s), so give them a fixed step (``--dt 1e-5``: ~5 s
per 10-s draw on 2 loaded cores) and fewer draws.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time

PAPER_CONTROLLERS = ("pid", "sign-smc", "diag-smc", "matrix-smc", "boundary-layer-smc",
                     "super-twisting")
SYSTEMS = ("spherical-pendulum", "triple-pendulum")
COLUMNS = ("system", "controller", "draws", "diverged", "max_e_q50", "max_e_q95", "max_e_q99",
           "max_e_max", "max_e_cvar95", "dE_q50", "dE_q95", "tv_q50", "within_tol",
           "assumptions_held", "draws_per_s", "wall_s")


def row_of(result, tol: float, wall_s: float | None = None) -> dict:
    """One table row: max_t‖e‖∞, ΔE = Σ_i ∫|u_i| dt (Eq. (58)), TV, tolerance, assumptions and the
    wall time of this process's ``run_sweep`` call (``None`` when every chunk was resumed)."""
    import numpy as np

    from smcjax.studies.stats import describe, fraction_within

    a, s = result.arrays, result.summary
    ok = ~a["diverged"]
    e = describe(np.max(a["max_abs_error"], axis=1)[ok])
    de = describe(np.sum(a["control_cost"], axis=1)[ok])
    tv = describe(np.sum(a["total_variation"], axis=1)[ok])
    held = (s["assumptions"] or {}).get("assumptions_held")
    t = result.metadata["timing"]
    return {
        "system": s["system"], "controller": s["controller"], "draws": s["draws"],
        "diverged": s["diverged_draws"],
        "max_e_q50": e["q50"], "max_e_q95": e["q95"], "max_e_q99": e["q99"], "max_e_max": e["max"],
        "max_e_cvar95": e["cvar95"], "dE_q50": de["q50"], "dE_q95": de["q95"], "tv_q50": tv["q50"],
        "within_tol": fraction_within(a["max_abs_error"], ok, tol),
        "assumptions_held": None if held is None else held["fraction"],
        "draws_per_s": t.get("draws_per_s"),
        "wall_s": wall_s,
    }


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def comparison_figure(results, system: str, path: str) -> None:
    """Box plots of max_t‖e‖∞ and ΔE per controller over the same draws."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    names = [r.summary["controller"] for r in results]
    for ax, (label, fn) in zip(axes, (
        ("max_t ‖e‖∞ (" + results[0].metadata["config"]["coordinate_unit"] + ")",
         lambda a: np.max(a["max_abs_error"], axis=1)),
        ("ΔE = Σ_i ∫|u_i| dt  (Eq. (58))", lambda a: np.sum(a["control_cost"], axis=1)),
    ), strict=True):
        data = [fn(r.arrays)[~r.arrays["diverged"]] for r in results]
        ax.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(names) + 1), names, rotation=25, fontsize=8)
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    n = results[0].summary["draws"]
    fig.suptitle(f"{system}: {n} draws per controller (whiskers 1–99 %)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--draws", type=int, default=200)
    p.add_argument("--t1", type=float, default=None, help="horizon in s (default: the paper's 10)")
    p.add_argument("--dt", type=float, default=None,
                   help="fixed step (default: the system's set-up; triple pendulum: adaptive)")
    p.add_argument("--systems", nargs="+", choices=SYSTEMS, default=["spherical-pendulum"])
    p.add_argument("--controllers", nargs="+", choices=PAPER_CONTROLLERS, default=list(PAPER_CONTROLLERS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--trajectories", type=int, default=16, help="draws with saved e(t) per sweep")
    p.add_argument("--tol", type=float, default=1e-3, help="max_t‖e‖∞ tolerance for the table")
    p.add_argument("--out", default="robustness-study", metavar="DIR")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--cpu-devices", default="auto", help="host devices on a CPU-only machine")
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from smcjax.studies.sweep import run_sweep, use_cpu_devices

    use_cpu_devices(args.cpu_devices)  # before any JAX computation
    jax.config.update("jax_enable_x64", True)

    rows, by_system = [], {}
    t_start = time.perf_counter()
    for system in args.systems:
        results = []
        for ctrl in args.controllers:
            folder = os.path.join(args.out, system, ctrl)
            resume = args.resume and os.path.exists(os.path.join(folder, "sweep.json"))
            print(f"== {system} / {ctrl} -> {folder}", flush=True)
            t_ctrl = time.perf_counter()
            r = run_sweep(system, ctrl, draws=args.draws, seed=args.seed, t1=args.t1, dt=args.dt,
                          chunk=args.chunk, trajectories=args.trajectories,
                          tolerances={"max_abs_error": args.tol}, out=folder, resume=resume)
            if results:  # the same draws for every controller
                for k in r.params():
                    if not np.array_equal(r.params()[k], results[0].params()[k]):
                        raise RuntimeError(f"{ctrl}: parameter draws differ from {args.controllers[0]}'s")
            wall = None if resume else time.perf_counter() - t_ctrl
            results.append(r)
            rows.append(row_of(r, args.tol, wall))
            print("   " + ", ".join(f"{k}={_fmt(v)}" for k, v in rows[-1].items()
                                    if k not in ("system", "controller")), flush=True)
            if not args.no_figures:
                from smcjax.plots.sweep import save_sweep_figures

                save_sweep_figures(r, os.path.join(folder, "figures"))
        by_system[system] = results
        if not args.no_figures:
            comparison_figure(results, system, os.path.join(args.out, f"{system}_comparison.png"))

    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "table.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    first = next(iter(by_system.values()))[0].metadata["config"]
    lines = [
        "# Robustness study: the paper's controllers over the same uncertain draws",
        "",
        f"draws per controller: {args.draws}, seed {args.seed}, t1 = {first['simulation']['t1']} s, "
        f"tolerance on max_t‖e‖∞: {args.tol:g}; uncertainty (uniform): "
        + "; ".join(f"{s}: " + ", ".join(f"{k} ±{100 * v:g} %" for k, v in
                                          rs[0].metadata['config']['uncertainty']['spread'].items())
                    for s, rs in by_system.items()),
        "",
        "max_e = max_t‖e‖∞ over coordinates; dE = Σ_i ΔE_i (Eq. (58)); tv = Σ_i total variation "
        "of u (chattering); statistics over non-diverged draws; assumptions_held = fraction with "
        "‖δq̈‖∞ < Γ and Eq. (29) / Eq. (41) at t0, t1 (n/a: no assumption).",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
    ]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in COLUMNS) + " |" for r in rows]
    lines += ["", f"total wall time {time.perf_counter() - t_start:.0f} s"]
    with open(os.path.join(args.out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(rows, f, indent=2)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
