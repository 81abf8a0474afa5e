"""Worst-case search against a large Monte-Carlo sweep (issue 14's targets), for each paper system.

    python studies/worst_case_study.py [--systems NAME ...] [--draws 10000] [--budget-fraction 0.1]
        [--spherical-t1 10] [--spherical-dt 1e-4] [--triple-t1 10] [--triple-dt H] [--starts 8] [--steps 8]
        [--seed-draws 32] [--out DIR] [--resume] [--chunk 1000] [--cpu-devices auto]

For each system (paper gains and controller, the default uncertainty box of ``smcjax sweep``, the
paper's horizon of 10 s; the spherical pendulum at its fixed DP5 step h = 1e-4, the triple pendulum at
its adaptive set-up rtol 1e-8 / atol 1e-12 unless ``--triple-dt`` gives a fixed step):

1. a ``--draws``-draw sweep (seed 0; ``smcjax.studies.sweep.run_sweep``, resumable) gives the worst
   max_t‖e‖∞ over its draws, at a cost of ``--draws`` simulations;
2. ``smcjax.studies.worst_case`` (seed 1: its own seeding sweep is independent of the big one) with
   ``budget = budget_fraction × draws`` simulations searches the same box for the worst max_t‖e‖∞;
3. both worst points are re-simulated with the search's reference solver (``simulate`` with a 4×
   finer fixed step, or 100× tighter tolerances);
4. the table reports both values (kernel and reference), both costs (simulations as counted, the
   search's measured-time equivalent and the wall times, with the 1-minute load average before and
   after each), the found parameters, where the worst point lies (corner / face / interior), all
   2^d corner values with the worst, where the sweep's worst draw lies (its distance to the worst
   corner in box units z ∈ [−1, 1]^d), and whether the targets hold: search ≥ sweep and search
   simulations ≤ budget_fraction × draws (counted with ``GRADIENT_COST`` per gradient, and with the
   run's own measured gradient/forward time ratio).

The defaults (32 seeding draws, 8 starts, 8 steps: 32 + 8 (16) corners + 8 + 8·8·10 = 688 (696)
counted simulations) leave room under 1,000 for a measured gradient/forward ratio up to ≈ 14.

Writes ``DIR/SYSTEM/sweep/`` (a full sweep folder), ``DIR/SYSTEM/sweep_timing.json`` (the wall time
of the sweep when it was computed, reported again when ``--resume`` reuses every chunk),
``DIR/SYSTEM/search/worst_case.json`` and ``worst_case.png``, ``DIR/SYSTEM/row.json``,
``DIR/comparison.json`` and ``DIR/comparison.md``.

Run time: the spherical pendulum's 10,000-draw sweep takes ≈ 250 s on a quiet 2-core machine
(README: 41.9 draws/s), the search a few minutes (a gradient batch of 8 lanes ≈ 8× a forward batch;
the 4× finer reference runs ≈ 1 min each); the triple pendulum's sweep ≈ 3 min (Rodas5P, 57.6
draws/s).  A machine shared with other jobs is several times slower: the README's table gives the
load of each measured run.  Peak memory ≈ 1-2 GB.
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


def load1() -> float:
    """The 1-minute load average (the machine is shared: every time is reported with it)."""
    return float(os.getloadavg()[0])


def timed_sweep(system: str, t1: float, dt: float | None, args, folder: str):
    """The big sweep and its wall time (from ``sweep_timing.json`` when a resume reused every chunk)."""
    timing_file = os.path.join(folder, "sweep_timing.json")
    resume = args.resume and os.path.exists(os.path.join(folder, "sweep", "sweep.json"))
    load0, t = load1(), time.perf_counter()
    sw = run_sweep(system, draws=args.draws, seed=0, t1=t1, dt=dt, chunk=args.chunk,
                   out=os.path.join(folder, "sweep"), resume=resume)
    timing = {"wall_s": time.perf_counter() - t, "load_before": load0, "load_after": load1(),
              "integration": ((sw.summary or {}).get("timing") or {}).get("integration"), "reused": False}
    n_chunks = sw.metadata["config"]["chunk_layout"]["chunks"]
    if resume and sw.metadata["resume"].get("chunks_reused") == n_chunks:  # nothing computed now
        if os.path.exists(timing_file):
            with open(timing_file) as f:
                return sw, {**json.load(f), "reused": True}
        return sw, {**timing, "wall_s": None, "reused": True}  # its computation was not timed here
    write_json(timing_file, timing)
    return sw, timing


def corner_distance(rep: dict, params: dict) -> float | None:
    """max_j |z_j − z*_j| of ``params`` from the worst corner z* (box units: 0 = on it, 2 = the far side)."""
    box, corners = rep["box"], rep.get("corners") or {}
    if "worst_corner" not in corners:
        return None
    z = [(params[k] - 0.5 * (box["lo"][k] + box["hi"][k])) / (0.5 * (box["hi"][k] - box["lo"][k]))
         for k in box["searched"]]
    return float(np.max(np.abs(np.asarray(z) - np.asarray(corners["z"][corners["worst_corner"]]))))


def study_system(system: str, t1: float, dt: float | None, args) -> dict:
    """Sweep, search, reference checks and the comparison row of one system."""
    folder = os.path.join(args.out, system)
    sw, sweep_timing = timed_sweep(system, t1, dt, args, folder)
    worst_draw = sweep_worst(sw)
    budget = int(args.budget_fraction * args.draws)
    load0, t = load1(), time.perf_counter()
    wc = worst_case(system, metric=METRIC, t1=t1, dt=dt, seed=1, starts=args.starts, steps=args.steps,
                    sweep_draws=args.seed_draws, budget=budget, out=os.path.join(folder, "search"),
                    callback=lambda s, v: print(f"  ascent step {s}: {np.max(v):.6g}", flush=True))
    search_wall, search_load = time.perf_counter() - t, (load0, load1())
    rep = wc.report
    print_worst_case(rep)
    save_worst_case_figure(rep, os.path.join(folder, "search"))
    ref = SolverSettings(**rep["reference"]["settings"])  # the search's reference solver
    t = time.perf_counter()
    sweep_ref = reference_value(system, rep["controller"], rep["gains"], worst_draw["params"], ref)
    sweep_ref_wall = time.perf_counter() - t
    sims = rep["simulations"]
    corners = rep.get("corners") or {}
    row = {
        "system": system, "controller": rep["controller"], "t1": t1, "dt": dt,
        "settings": rep["settings"]["describe"], "reference_settings": rep["reference"]["describe"],
        "sweep_integration": sweep_timing.get("integration"), "search_engine": rep.get("engine"),
        "sweep_draws": args.draws, "sweep_worst": worst_draw["value"], "sweep_worst_reference": sweep_ref,
        "sweep_worst_reference_wall_s": sweep_ref_wall,
        "sweep_worst_params": worst_draw["params"], "sweep_diverged_draws": worst_draw["diverged_draws"],
        "sweep_worst_distance_to_worst_corner": corner_distance(rep, worst_draw["params"]),
        "sweep_wall_s": sweep_timing["wall_s"], "sweep_load": [sweep_timing["load_before"], sweep_timing["load_after"]],
        "sweep_reused": sweep_timing["reused"], "sweep_simulations": args.draws,
        "search_worst": rep["worst"]["value"], "search_worst_reference": (rep.get("reference") or {}).get("value"),
        "search_worst_params": rep["worst"]["params"], "search_found_by": rep["worst"]["source"],
        "search_location": rep["worst"]["location"], "search_ascent_best": (rep.get("ascent_best") or {}).get("value"),
        "corners_worst": corners.get("worst_value"), "worst_is_on_a_corner": corners.get("worst_is_on_a_corner"),
        "corners_worst_params": corners.get("worst_params"), "corner_values": corners.get("values"),
        "search_simulations": sims["total"], "search_measured_equivalent": sims.get("measured_equivalent"),
        "search_budget": budget, "search_wall_s": search_wall, "search_load": list(search_load),
        "search_timing": rep["timing"], "search_reference_wall_s": (rep.get("reference") or {}).get("wall_s"),
        "measured_gradient_cost": rep["timing"].get("measured_gradient_cost"),
        "target_at_least_as_bad": rep["worst"]["value"] >= worst_draw["value"],
        "target_ascent_alone_at_least_as_bad": (rep.get("ascent_best") or {}).get("value", -np.inf)
        >= worst_draw["value"],
        "target_cost": sims["total"] <= args.budget_fraction * args.draws,
        "target_cost_measured": (sims.get("measured_equivalent") or np.inf) <= args.budget_fraction * args.draws,
        "diverged_points": len(rep["diverged_points"]),
    }
    write_json(os.path.join(folder, "row.json"), row)
    return row


def markdown(rows: list[dict]) -> str:
    cols = ("system", "settings", "sweep_draws", "sweep_worst", "sweep_worst_reference", "search_worst",
            "search_worst_reference", "search_found_by", "search_location", "search_ascent_best", "corners_worst",
            "sweep_worst_distance_to_worst_corner", "search_simulations", "search_measured_equivalent",
            "sweep_wall_s", "sweep_load", "search_wall_s", "search_load", "target_at_least_as_bad",
            "target_ascent_alone_at_least_as_bad", "target_cost", "target_cost_measured")

    def fmt(v) -> str:
        if isinstance(v, float):
            return f"{v:.6g}"
        return "/".join(f"{x:.2f}" for x in v) if isinstance(v, list) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "Found parameters:"]
    lines += [f"- {r['system']}: search {r['search_worst_params']}; sweep worst draw {r['sweep_worst_params']}; "
              f"worst corner {r['corners_worst_params']}" for r in rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(SYSTEMS))
    p.add_argument("--draws", type=int, default=10_000)
    p.add_argument("--budget-fraction", type=float, default=0.1)
    p.add_argument("--spherical-t1", type=float, default=10.0)
    p.add_argument("--spherical-dt", type=float, default=1e-4)
    p.add_argument("--triple-t1", type=float, default=10.0)
    p.add_argument("--triple-dt", type=float, default=None,
                   help="a fixed step for the triple pendulum (default: its adaptive set-up, rtol 1e-8 / atol 1e-12)")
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
    for system in args.systems:
        print(f"== {system}", flush=True)
        print(json.dumps(study_system(system, *horizons[system], args), indent=1), flush=True)
    rows = []  # this run's systems and those an earlier run into the same DIR left (their row.json)
    for system in SYSTEMS:
        path = os.path.join(args.out, system, "row.json")
        if os.path.exists(path):
            with open(path) as f:
                rows.append(json.load(f))
    os.makedirs(args.out, exist_ok=True)
    write_json(os.path.join(args.out, "comparison.json"), {"rows": rows, "argv": sys.argv[1:]})
    with open(os.path.join(args.out, "comparison.md"), "w") as f:
        f.write(markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
