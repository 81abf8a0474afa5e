"""Worst-case search against a large Monte-Carlo sweep (issue 14's targets), for each paper system.

    python studies/worst_case_study.py [--systems NAME ...] [--draws 10000] [--budget-fraction 0.1]
        [--spherical-t1 10] [--triple-t1 0.5] [--triple-dt 1e-5] [--starts 8] [--steps 8] [--seed-draws 32]
        [--out DIR] [--resume] [--chunk 1000] [--cpu-devices auto]

For each system (paper gains and controller, the default uncertainty box of ``smcjax sweep``):

1. a ``--draws``-draw sweep (seed 0; ``smcjax.studies.sweep.run_sweep``, resumable) gives the worst
   max_t‖e‖∞ over its draws, at a cost of ``--draws`` simulations;
2. ``smcjax.studies.worst_case`` (seed 1: its own seeding sweep is independent of the big one) with
   ``budget = budget_fraction × draws`` simulations searches the same box for the worst max_t‖e‖∞;
3. both worst points are re-simulated with the reference solver (a 4× finer fixed step);
4. the table reports both values (kernel and reference), both costs (simulations as counted, the
   search's measured-time equivalent and the wall times), the found parameters, where the worst
   point lies (corner / face / interior) and the worst of the 2^d corners, and whether the targets
   hold: search ≥ sweep and search simulations ≤ budget_fraction × draws (counted with
   ``GRADIENT_COST`` per gradient, and with the run's own measured gradient/forward time ratio).

The defaults (32 seeding draws, 8 starts, 8 steps: 32 + 8 (16) corners + 8 + 8·8·10 = 688 (696)
counted simulations) leave room under 1,000 for a measured gradient/forward ratio up to ≈ 14.

Writes ``DIR/SYSTEM/sweep/`` (a full sweep folder), ``DIR/SYSTEM/search/worst_case.json`` and
``worst_case.png``, ``DIR/comparison.json`` and ``DIR/comparison.md``.

Expected run time, from the development runs on this project's 2-core CPU (shared with other jobs;
a quiet machine is faster): spherical pendulum at 10 s (10⁵ steps): the 10,000-draw sweep ≈ 250 s
(README: 41.9 draws/s, quiet), the search ≈ 4-6 min (compile ≈ 30 s; a gradient batch of 8 lanes
took 2.9 s per 10⁴ steps, a forward batch 0.34 s; the 4× finer reference run ≈ 1 min) — about
10 min in all.  Triple pendulum at 0.5 s, h = 1e-5 (5·10⁴ steps): the search ≈ 8-10 min (gradient
batch 9.4 s, forward batch 0.83 s per 10⁴ steps), the 10,000-draw sweep 0.5-1.5 h on 2 cores
(minutes on a GPU).  Peak memory ≈ 1-2 GB (reverse mode keeps ≈ 1 KB per lane and step).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from smcjax._io import write_json
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.simulate import simulate
from smcjax.control.controllers import make_controller
from smcjax.plots.worst_case import save_worst_case_figure
from smcjax.studies.sweep import run_sweep, use_cpu_devices
from smcjax.studies.worst_case_search import metric_value, print_worst_case, worst_case
from smcjax.systems import get_example

SYSTEMS = ("spherical-pendulum", "triple-pendulum")
METRIC = "max_abs_error"


def sweep_worst(result) -> dict:
    """The worst valid draw of a sweep in max_t‖e‖∞ (max over the coordinates)."""
    a = result.arrays
    e = np.max(a["max_abs_error"], axis=1)
    e = np.where(a["diverged"], -np.inf, e)
    i = int(np.argmax(e))
    names = result.metadata["config"]["uncertainty"]["names"]
    return {"draw": i, "value": float(e[i]), "params": {k: float(a[f"param_{k}"][i]) for k in names},
            "diverged_draws": int(np.sum(a["diverged"]))}


def reference_value(system: str, controller: str, gains: dict, params: dict, settings) -> float:
    """max_t‖e‖∞ of one draw re-simulated with ``settings`` (the reference solver)."""
    res = simulate(get_example(system).problem(actual=params), make_controller(controller, gains),
                   **settings.simulate_kwargs())
    return float(metric_value(res.metrics, METRIC))


def study_system(system: str, t1: float, dt: float, args) -> dict:
    """Sweep, search, reference checks and the comparison row of one system."""
    folder = os.path.join(args.out, system)
    t = time.perf_counter()
    sw = run_sweep(system, draws=args.draws, seed=0, t1=t1, dt=dt, chunk=args.chunk,
                   out=os.path.join(folder, "sweep"),
                   resume=args.resume and os.path.exists(os.path.join(folder, "sweep", "sweep.json")))
    sweep_wall = time.perf_counter() - t
    worst_draw = sweep_worst(sw)
    budget = int(args.budget_fraction * args.draws)
    t = time.perf_counter()
    wc = worst_case(system, metric=METRIC, t1=t1, dt=dt, seed=1, starts=args.starts, steps=args.steps,
                    sweep_draws=args.seed_draws, budget=budget, out=os.path.join(folder, "search"),
                    callback=lambda s, v: print(f"  ascent step {s}: {np.max(v):.6g}", flush=True))
    search_wall = time.perf_counter() - t
    rep = wc.report
    print_worst_case(rep)
    save_worst_case_figure(rep, os.path.join(folder, "search"))
    ref = SolverSettings(**rep["reference"]["settings"])  # the search's reference solver
    sweep_ref = reference_value(system, rep["controller"], rep["gains"], worst_draw["params"], ref)
    sims = rep["simulations"]
    corners = rep.get("corners") or {}
    return {
        "system": system, "controller": rep["controller"], "t1": t1, "dt": dt,
        "sweep_draws": args.draws, "sweep_worst": worst_draw["value"], "sweep_worst_reference": sweep_ref,
        "sweep_worst_params": worst_draw["params"], "sweep_diverged_draws": worst_draw["diverged_draws"],
        "sweep_wall_s": sweep_wall, "sweep_simulations": args.draws,
        "search_worst": rep["worst"]["value"], "search_worst_reference": (rep.get("reference") or {}).get("value"),
        "search_worst_params": rep["worst"]["params"], "search_found_by": rep["worst"]["source"],
        "search_location": rep["worst"]["location"], "search_ascent_best": (rep.get("ascent_best") or {}).get("value"),
        "corners_worst": corners.get("worst_value"), "worst_is_on_a_corner": corners.get("worst_is_on_a_corner"),
        "search_simulations": sims["total"], "search_measured_equivalent": sims.get("measured_equivalent"),
        "search_budget": budget, "search_wall_s": search_wall,
        "measured_gradient_cost": rep["timing"].get("measured_gradient_cost"),
        "target_at_least_as_bad": rep["worst"]["value"] >= worst_draw["value"],
        "target_ascent_alone_at_least_as_bad": (rep.get("ascent_best") or {}).get("value", -np.inf)
        >= worst_draw["value"],
        "target_cost": sims["total"] <= args.budget_fraction * args.draws,
        "target_cost_measured": (sims.get("measured_equivalent") or np.inf) <= args.budget_fraction * args.draws,
        "diverged_points": len(rep["diverged_points"]),
    }


def markdown(rows: list[dict]) -> str:
    cols = ("system", "t1", "dt", "sweep_draws", "sweep_worst", "sweep_worst_reference", "search_worst",
            "search_worst_reference", "search_found_by", "search_location", "corners_worst", "search_simulations",
            "search_measured_equivalent", "sweep_wall_s", "search_wall_s", "target_at_least_as_bad", "target_cost")
    fmt = lambda v: f"{v:.6g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "Found parameters:"]
    lines += [f"- {r['system']}: search {r['search_worst_params']}; sweep worst draw {r['sweep_worst_params']}"
              for r in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    p.add_argument("--draws", type=int, default=10_000)
    p.add_argument("--budget-fraction", type=float, default=0.1)
    p.add_argument("--spherical-t1", type=float, default=10.0)
    p.add_argument("--spherical-dt", type=float, default=1e-4)
    p.add_argument("--triple-t1", type=float, default=0.5)
    p.add_argument("--triple-dt", type=float, default=1e-5)
    p.add_argument("--starts", type=int, default=8)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--seed-draws", type=int, default=32, help="draws of the search's own seeding sweep")
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--out", default="worst-case-study", metavar="DIR")
    p.add_argument("--resume", action="store_true", help="reuse the finished sweep chunks in DIR")
    p.add_argument("--cpu-devices", default="auto", help="host devices on a CPU-only machine")
    args = p.parse_args(argv)
    use_cpu_devices(args.cpu_devices)  # before any JAX computation
    jax.config.update("jax_enable_x64", True)
    horizons = {"spherical-pendulum": (args.spherical_t1, args.spherical_dt),
                "triple-pendulum": (args.triple_t1, args.triple_dt)}
    rows = []
    for system in args.systems:
        print(f"== {system}", flush=True)
        rows.append(study_system(system, *horizons[system], args))
        print(json.dumps(rows[-1], indent=1), flush=True)
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "comparison.json"), {"rows": rows, "argv": sys.argv[1:]})
    with open(os.path.join(args.out, "comparison.md"), "w") as f:
        f.write(markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
