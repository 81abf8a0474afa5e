"""The sampled-data batch kernel (issue 21): its loop body plain, with the small linear algebra lowered
(scalar and vector forms), and the continuous fixed-step kernel on the same draws, side by side.

    python benchmarks/sampled.py [--system spherical-pendulum] [--draws 1024] [--t1 0.5] [--ts 5e-4]
                                 [--dt 1e-4] [--noise 1e-5] [--repeats 3] [--out benchmarks/sampled.json]

Each variant: compile (s, one program) and the median run over ``--repeats`` calls (s), the per-draw
per-simulated-second cost, the ratio to the plain body, and the largest relative difference of the metrics
from the plain body's.  One process, one XLA device, CPU times printed beside wall times
(the machine is shared: ratios are what to read).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="spherical-pendulum")
    ap.add_argument("--draws", type=int, default=1024)
    ap.add_argument("--t1", type=float, default=0.5)
    ap.add_argument("--ts", type=float, default=5e-4, help="sample period (s)")
    ap.add_argument("--dt", type=float, default=1e-4, help="largest sub-step (s)")
    ap.add_argument("--noise", type=float, default=1e-5, help="σ of the position noise (0: none)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variants", default="none,scalar,vector,continuous")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import smcjax as s
    from smcjax.batch.dispatch import example_builder
    from smcjax.batch.sampled import simulate_sampled_batch_from_params
    from smcjax.studies.tune import sample_draws
    from smcjax.systems import get_example

    ex = get_example(a.system)
    name = ex.default_controller if a.system != "spherical-pendulum" else "diag-smc"
    ctrl = s.make_controller(name, ex.gains[name])
    params = sample_draws(ex, a.draws, 0)
    build = example_builder(ex)
    impl = s.Implementation(a.ts, noise={"q": a.noise} if a.noise else None)
    rows, ref = [], None
    for v in a.variants.split(","):
        if v == "continuous":
            def call():
                return s.simulate_batch(build, params, ctrl, t1=a.t1, dt=a.dt, method="fixed-step")
        else:
            def call(v=v):
                return simulate_sampled_batch_from_params(build, params, ctrl, impl, t1=a.t1, dt=a.dt,
                                                          lower_linalg=v)
        c0, w0 = _cpu(), time.perf_counter()
        r = jax.block_until_ready(call())
        first_wall, first_cpu = time.perf_counter() - w0, _cpu() - c0
        walls, cpus = [], []
        for _ in range(a.repeats):
            c0, w0 = _cpu(), time.perf_counter()
            r = jax.block_until_ready(call())
            walls.append(time.perf_counter() - w0)
            cpus.append(_cpu() - c0)
        run = float(np.median(walls))
        m = {f: np.asarray(getattr(r.metrics, f)) for f in ("max_abs_error", "control_cost", "total_variation")}
        m["diverged"] = np.asarray(r.diverged)
        if v == "none":
            ref = m
        diff = None
        if ref is not None and v != "continuous":  # over the draws that stayed finite in both
            ok = ~(m["diverged"] | ref["diverged"])
            diff = max(float(np.max(np.abs(m[k][ok] - ref[k][ok]) / np.maximum(np.abs(ref[k][ok]), 1e-300),
                                    initial=0.0)) for k in m if k != "diverged")
            if not np.array_equal(m["diverged"], ref["diverged"]):
                diff = float("inf")  # a draw diverged in one variant only
        rows.append({"variant": v, "compile_s": first_wall - run, "run_s": run, "run_cpu_s": float(np.median(cpus)),
                     "first_call_cpu_s": first_cpu,
                     "us_per_draw_second": 1e6 * run / (a.draws * a.t1), "max_rel_diff_vs_plain": diff,
                     "diverged": int(np.sum(np.asarray(r.diverged)))})
        print(json.dumps(rows[-1]), flush=True)
    base = next((r["run_s"] for r in rows if r["variant"] == "none"), None)
    print(f"\n{a.system}, {a.draws} draws x {a.t1} s, Ts = {a.ts:g} s, sub-step <= {a.dt:g} s, noise σ_q = {a.noise:g}")
    print("| variant | compile (s) | run (s) | run CPU (s) | µs per draw-second | run vs plain | max rel. diff |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = "" if base is None else f"{base / r['run_s']:.2f}×"
        d = "" if r["max_rel_diff_vs_plain"] is None else f"{r['max_rel_diff_vs_plain']:.1e}"
        print(f"| {r['variant']} | {r['compile_s']:.1f} | {r['run_s']:.3f} | {r['run_cpu_s']:.3f} | "
              f"{r['us_per_draw_second']:.1f} | {ratio} | {d} |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"args": vars(a), "rows": rows, "load_average": os.getloadavg()}, f, indent=2)


if __name__ == "__main__":
    main()
