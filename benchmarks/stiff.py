"""Stiff triple pendulum (Sect. 4.2): explicit vs implicit integration, side by side, at equal accuracy.

    python benchmarks/stiff.py [--draws 8] [--t1 10] [--cases paper,high] [--json stiff.json]

For the paper's matrix-SMC gains (Eq. (47): Γ = 40, λ_M = 30, ε = 1e-2, η = 50, ρ ≈ 1.2e5) and
for Γ = 400, λ_M = 50 (ρ ≈ 2e6) it integrates the same ``--draws`` uncertain actual systems
(±10 % masses, ±5 % g, uniform, seed 0) with

* ``fixed-dp5``: the batched fixed-step Dormand–Prince 5 kernel (``simulate_batch(...,
  method="fixed-step")``) at h = 1e-5 (paper gains; the reference) or the largest step the
  stability guard allows (high gains),
* ``dopri5``: adaptive explicit Dopri5 (vmapped diffrax), the paper's rtol 1e-8, atol 1e-12,
* ``kvaerno5``: adaptive L-stable implicit Kvaerno5 (vmapped diffrax) at two tolerances, and
  ``kvaerno5-pi`` at rtol 1e-5 with a damped PI step controller (pcoeff 0.4, icoeff 0.3: fewer
  rejected steps),
(an IMEX KenCarp4 split with the feedback M_a⁻¹ M u implicit was tried and dropped: on the triple
pendulum it took 3.8e5 steps and missed max|e| by ~30 % while reporting success),

and prints, per method, compile time, wall time per trajectory (median of ``--repeats``), the
projected time for 1,000 draws (per-trajectory time × 1,000, one process on this machine), and
the largest relative deviation of max|e_i|, max|ė_i|, ΔE_i and max|u_i| from the reference
over all draws and coordinates.  Results go to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import numpy as np  # noqa: E402

from smcjax.batch import example_builder, simulate_batch  # noqa: E402
from smcjax.closedloop.simulate import ode_norm  # noqa: E402
from smcjax.closedloop.stability import check_step  # noqa: E402
from smcjax.control.controllers import make_controller  # noqa: E402
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet  # noqa: E402
from smcjax.systems import get_example  # noqa: E402

CASES = {
    "paper": {"gamma": 40.0, "lambda_max": 30.0},
    "high": {"gamma": 400.0, "lambda_max": 50.0},
}
METRICS = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control")


def methods(case: str, dt_fixed: float):
    out = [
        ("fixed-dp5", dict(method="fixed-step", dt=dt_fixed)),
        ("dopri5 1e-8/1e-12", dict(method="diffrax", dt=None, rtol=1e-8, atol=1e-12,
                                   solver=diffrax.Dopri5())),
        ("kvaerno5 1e-6/1e-9", dict(method="diffrax", dt=None, rtol=1e-6, atol=1e-9,
                                    solver=diffrax.Kvaerno5())),
        ("kvaerno5 1e-8/1e-12", dict(method="diffrax", dt=None, rtol=1e-8, atol=1e-12,
                                     solver=diffrax.Kvaerno5())),
    ]
    out.append(("kvaerno5-pi 1e-5/1e-8", dict(
        method="diffrax", dt=None, solver=diffrax.Kvaerno5(),
        stepsize_controller=diffrax.PIDController(rtol=1e-5, atol=1e-8, pcoeff=0.4, icoeff=0.3,
                                                  norm=ode_norm))))
    return out


def time_method(build, params, ctrl, t1, kw, repeats):
    t = time.perf_counter()
    r = jax.block_until_ready(simulate_batch(build, params, ctrl, t1=t1, **kw))
    first = time.perf_counter() - t
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = jax.block_until_ready(simulate_batch(build, params, ctrl, t1=t1, **kw))
        walls.append(time.perf_counter() - t)
    run = statistics.median(walls)
    return r, max(first - run, 0.0), run, walls


def rel_dev(r, ref):
    out = {}
    for k in METRICS:
        a = np.asarray(getattr(r.metrics, k))
        b = np.asarray(getattr(ref.metrics, k))
        out[k] = float(np.max(np.abs(a / b - 1.0))) if np.all(np.isfinite(a)) else float("inf")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--t1", type=float, default=10.0)
    ap.add_argument("--cases", default="paper,high")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--only", default=None, help="comma-separated method names to run")
    ap.add_argument("--json", default="stiff.json")
    args = ap.parse_args(argv)
    ex = get_example("triple-pendulum")
    uset = UncertaintySet(ex.actual_keys, ex.nominal_params, DEFAULT_SPREADS[ex.name])
    params = uset.sample(0, np.arange(args.draws))
    build = example_builder(ex)
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "devices": [str(d) for d in jax.devices()],
                           "jax": jax.__version__, "diffrax": diffrax.__version__},
               "draws": args.draws, "t1": args.t1, "cases": {}}
    for case in args.cases.split(","):
        gains = {**ex.gains["matrix-smc"], **CASES[case]}
        ctrl = make_controller("matrix-smc", gains)
        rep = check_step(ex.problem(actual={k: float(v[0]) for k, v in params.items()}), ctrl,
                         1e-5, bounds=uset.bounds(), configurations="angles")
        dt_fixed = 1e-5 if rep.stable else float(f"{rep.suggested_dt:.1g}")
        print(f"\n== {case}: Γ={gains['gamma']:g} λ_M={gains['lambda_max']:g}  fastest rate "
              f"{rep.rate:.3g}/s, largest stable DP5 step {rep.max_stable_dt:.3g} s  "
              f"(fixed-dp5 at h={dt_fixed:g}); {args.draws} draws x {args.t1:g} s", flush=True)
        rows = []
        ref = None
        for name, kw in methods(case, dt_fixed):
            if args.only and name.split()[0] not in args.only.split(","):
                continue
            r, comp, run, walls = time_method(build, params, ctrl, args.t1, kw, args.repeats)
            steps = np.asarray(r.num_steps)
            sc = kw.get("stepsize_controller")
            row = {"method": name, "dt": kw.get("dt"),
                   "rtol": kw.get("rtol", getattr(sc, "rtol", None)),
                   "compile_s": comp, "run_s": run, "walls_s": walls,
                   "per_traj_s": run / args.draws, "projected_1000_s": run / args.draws * 1000,
                   "steps_median": float(np.median(steps)),
                   "rejected_median": float(np.median(np.asarray(r.num_rejected_steps))),
                   "diverged": int(np.sum(np.asarray(r.diverged)))}
            if ref is None:
                ref = r
                row["reference"] = True
            row["max_rel_dev"] = rel_dev(r, ref)
            rows.append(row)
            print(f"  {name:<22} compile {comp:6.1f} s  run {run:8.2f} s  "
                  f"{row['per_traj_s']*1e3:9.1f} ms/traj  1000 draws ≈ {row['projected_1000_s']:7.0f} s  "
                  f"steps {row['steps_median']:>9.0f} (rej {row['rejected_median']:.0f})  "
                  "dev " + " ".join(f"{k.split('_')[-1] if k != 'max_abs_error' else 'err'}="
                                    f"{v:.2e}" for k, v in row["max_rel_dev"].items()), flush=True)
        base = rows[0]["per_traj_s"]
        for row in rows:
            row["speedup_vs_first"] = base / row["per_traj_s"]
        print("  speed-up vs " + rows[0]["method"] + ": " +
              ", ".join(f"{r['method']} {r['speedup_vs_first']:.2f}x" for r in rows[1:]))
        results["cases"][case] = {"gains": gains, "stability": rep.to_dict(), "rows": rows,
                                  "reference": rows[0]["method"]}
    with open(args.json, "w") as f:
        json.dump(results, f, indent=2, default=str)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
