"""The per-draw adaptive batched kernel against the old adaptive path (vmapped diffrax), side by side.

    python benchmarks/adaptive.py [--draws 8 64] [--t1 1] [--repeats 3] [--json out.json]
    python benchmarks/adaptive.py --linsolve [--draws 64 1024]

Triple pendulum, paper gains (matrix SMC, Eq. (47): Γ = 40, λ_M = 30, ε = 1e-2, η = 50), the same
uncertain actual systems as ``smcjax sweep triple-pendulum --seed 0`` (±10 % masses, ±5 % g,
uniform), rows:

* ``kernel dopri5`` at rtol 1e-8 / atol 1e-12 (the paper's Sect. 4.2) and at the kernel's default
  tolerances (:data:`smcjax.batch.adaptive.DEFAULT_RTOL`/``DEFAULT_ATOL``);
* ``kernel rodas5p`` at the same two tolerances (L-stable Rosenbrock, one Jacobian and one W⁻¹
  per attempt), and at the default tolerances with ``linsolve="lapack"`` (batched LAPACK LU);
* ``diffrax dopri5`` at 1e-8 / 1e-12: ``simulate_batch(..., method="diffrax")`` (``jax.vmap`` of
  ``simulate``: the path sweeps took before the adaptive kernel).

Per row: compile (``jax.jit(simulate_batch).lower(params).compile()``: tracing + XLA), the
median run time of ``--repeats`` calls after a warm-up call, ms per draw and simulated second,
the attempted / accepted / rejected steps per draw (mean over draws), the time ratio to the
diffrax row, and the largest deviation of max|e|, ΔE, max|u| from the Rodas5P 1e-8 row
(‖a_i − b_i‖∞/‖b_i‖∞ over the coordinates of draw i, max over draws: a coordinate whose value is
below the tolerance's resolution, e.g. max|e₃| ≈ 1e-9 rad, does not dominate).
Every variant runs in this one process, one after the other; the machine's load average is
printed with the table (timings on a shared machine are noisy: compare rows of one run).

``--linsolve`` times the ways the Rosenbrock stages can solve with W (one factorisation + 8
solves per draw on (N, 15, 15) matrices, :mod:`smcjax.batch.linsolve`).  ``--reference H`` adds
a fixed-step DP5 run at step H (e.g. 2e-6: converged) and every row's deviation from it.
``--gradients`` times d(Σ∫e²)/dΓ through the Rodas5P kernel: the forward run, ``jax.jvp``
(forward mode) and ``jax.value_and_grad`` (``gradients="reverse"``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from smcjax.batch import example_builder, simulate_batch  # noqa: E402
from smcjax.batch import linsolve as ls  # noqa: E402
from smcjax.batch.adaptive import DEFAULT_ATOL, DEFAULT_RTOL  # noqa: E402
from smcjax.control.controllers import make_controller  # noqa: E402
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet  # noqa: E402
from smcjax.systems import get_example  # noqa: E402

METRICS = ("max_abs_error", "control_cost", "max_abs_control")


def rows(t1):
    paper = dict(t1=t1, rtol=1e-8, atol=1e-12)
    default = dict(t1=t1, rtol=DEFAULT_RTOL, atol=DEFAULT_ATOL)
    tag = f"{DEFAULT_RTOL:g}/{DEFAULT_ATOL:g}"
    return [
        ("kernel rodas5p 1e-8/1e-12", dict(method="adaptive", adaptive_method="rodas5p", dt=None, **paper)),
        (f"kernel rodas5p {tag}", dict(method="adaptive", adaptive_method="rodas5p", dt=None, **default)),
        (f"kernel rodas5p {tag} lapack", dict(method="adaptive", adaptive_method="rodas5p", dt=None,
                                             linsolve="lapack", **default)),
        ("kernel dopri5 1e-8/1e-12", dict(method="adaptive", adaptive_method="dopri5", dt=None, **paper)),
        (f"kernel dopri5 {tag}", dict(method="adaptive", adaptive_method="dopri5", dt=None, **default)),
        ("diffrax dopri5 1e-8/1e-12", dict(method="diffrax", dt=None, **paper)),
    ]


def draws(example, n):
    """The first ``n`` draws of ``smcjax sweep triple-pendulum --seed 0`` (uniform, default spreads)."""
    uset = UncertaintySet(example.actual_keys, example.nominal_params, DEFAULT_SPREADS[example.name])
    return {k: jnp.asarray(v) for k, v in uset.sample(0, np.arange(n)).items()}


def vector_rel(a, b, key):
    x, y = (np.asarray(getattr(res.metrics, key)) for res in (a, b))
    x, y = x.reshape(x.shape[0], -1), y.reshape(y.shape[0], -1)
    return float(np.max(np.max(np.abs(x - y), axis=1) / np.max(np.abs(y), axis=1)))


def time_row(build, params, ctrl, kw, repeats):
    """Compile (``jax.jit(...).lower().compile()``) and the median of ``repeats`` timed calls."""
    fn = jax.jit(lambda p: simulate_batch(build, p, ctrl, **kw))
    t = time.perf_counter()
    compiled = fn.lower(params).compile()
    compile_s = time.perf_counter() - t
    r = jax.block_until_ready(compiled(params))  # warm-up
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = jax.block_until_ready(compiled(params))
        walls.append(time.perf_counter() - t)
    return r, dict(compile_s=compile_s, run_s=statistics.median(walls), runs=walls)


def bench_kernels(args):
    ex = get_example("triple-pendulum")
    ctrl = make_controller("matrix-smc", ex.gains["matrix-smc"])
    build = example_builder(ex)
    out = []
    for n in args.draws:
        params = draws(ex, n)
        results = {}
        for name, kw in rows(args.t1):
            if args.only and not any(o in name for o in args.only):
                continue
            r, tim = time_row(build, params, ctrl, kw, args.repeats)
            rec = dict(row=name, draws=n, t1=args.t1, **tim,
                       ms_per_draw_second=1e3 * tim["run_s"] / (n * args.t1),
                       steps=float(np.mean(r.num_steps)), accepted=float(np.mean(r.num_accepted_steps)),
                       rejected=float(np.mean(r.num_rejected_steps)),
                       diverged=int(np.sum(np.asarray(r.diverged))))
            results[name] = r
            out.append(rec)
            print(f"  {name:28s} N={n:5d} compile {rec['compile_s']:6.1f} s  run {rec['run_s']:8.3f} s  "
                  f"steps/draw {rec['steps']:9.0f} (acc {rec['accepted']:.0f}, rej {rec['rejected']:.0f})",
                  flush=True)
        if args.reference:
            r, tim = time_row(build, params, ctrl, dict(method="fixed-step", t1=args.t1, dt=args.reference), 1)
            print(f"  fixed-step dopri5 h={args.reference:g} reference: run {tim['run_s']:.1f} s", flush=True)
            for o in out:
                if o["draws"] == n:
                    o["max_rel_dev_vs_fixed_step"] = {k: vector_rel(results[o["row"]], r, k) for k in
                                                      ("max_abs_error", "max_abs_error_rate", "control_cost",
                                                       "max_abs_control", "max_uncertainty_inf_norm")}
                    print(f"    {o['row']:28s} vs reference: "
                          + ", ".join(f"{k} {v:.1e}" for k, v in o["max_rel_dev_vs_fixed_step"].items()))
        ref = results.get("kernel rodas5p 1e-8/1e-12")
        base = [o["run_s"] for o in out if o["draws"] == n and o["row"].startswith("diffrax")]
        for o in out:
            if o["draws"] != n:
                continue
            if base:
                o["x_vs_diffrax"] = base[0] / o["run_s"]
            if ref is not None:
                o["max_rel_dev_vs_rodas5p_1e-8"] = max(vector_rel(results[o["row"]], ref, k) for k in METRICS)
    return out


def bench_gradients(args):
    import equinox as eqx  # noqa: PLC0415 (only this mode)

    ex = get_example("triple-pendulum")
    ctrl = make_controller("matrix-smc", ex.gains["matrix-smc"])
    build = example_builder(ex)
    out = []
    for n in args.draws:
        params = draws(ex, n)

        def loss(gamma, gradients, params=params):
            c = eqx.tree_at(lambda c: c.gamma, ctrl, gamma)
            r = simulate_batch(build, params, c, method="adaptive", adaptive_method="rodas5p", dt=None,
                               t1=args.t1, rtol=DEFAULT_RTOL, atol=DEFAULT_ATOL, gradients=gradients,
                               max_steps=args.max_steps)
            return jnp.sum(r.metrics.integral_squared_error)

        fns = {"forward run": jax.jit(lambda g: loss(g, "forward")),
               "jvp (forward mode)": jax.jit(lambda g: jax.jvp(lambda x: loss(x, "forward"), (g,),
                                                               (jnp.ones_like(g),))),
               "value_and_grad (reverse)": jax.jit(jax.value_and_grad(lambda g: loss(g, "reverse")))}
        base = None
        for name, f in fns.items():
            t = time.perf_counter()
            c = f.lower(ctrl.gamma).compile()
            comp = time.perf_counter() - t
            val = jax.block_until_ready(c(ctrl.gamma))
            walls = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                jax.block_until_ready(c(ctrl.gamma))
                walls.append(time.perf_counter() - t)
            run = statistics.median(walls)
            base = run if base is None else base
            rec = dict(mode=name, draws=n, t1=args.t1, compile_s=comp, run_s=run, x_forward=run / base,
                       value=jax.tree_util.tree_map(float, val))
            out.append(rec)
            print(f"  {name:26s} N={n:5d} compile {comp:6.1f} s  run {run:7.3f} s  ({run / base:.1f}x the "
                  f"forward run)  {rec['value']}", flush=True)
    return out


def bench_linsolve(args):
    rng = np.random.default_rng(0)
    out = []
    for n in args.draws:
        A = jnp.asarray(rng.normal(size=(n, 15, 15)) + 5 * np.eye(15))
        B = [jnp.asarray(rng.normal(size=(n, 15))) for _ in range(8)]
        for name, (factor, solve) in ls.SOLVERS.items():
            if name == "unrolled":
                # O(n³) traced scalars: XLA:CPU takes minutes for n = 15 (module docstring)
                continue
            f = jax.jit(jax.vmap(lambda a, bs, factor=factor, solve=solve: [solve(factor(a), b) for b in bs],
                                 in_axes=(0, [0] * 8)))
            t = time.perf_counter()
            c = f.lower(A, B).compile()
            comp = time.perf_counter() - t
            jax.block_until_ready(c(A, B))
            walls = []
            for _ in range(args.repeats * 10):
                t = time.perf_counter()
                jax.block_until_ready(c(A, B))
                walls.append(time.perf_counter() - t)
            rec = dict(solver=name, draws=n, compile_s=comp, run_ms=1e3 * statistics.median(walls))
            out.append(rec)
            print(f"  {name:10s} N={n:5d} compile {comp:5.2f} s  factor + 8 solves {rec['run_ms']:8.3f} ms", flush=True)
    return out


def table(out):
    lines = ["| row | draws | compile s | run s | ms/draw-s | steps/draw (acc/rej) | × diffrax | max rel dev |",
             "|---|---|---|---|---|---|---|---|"]
    for o in out:
        x = o.get("x_vs_diffrax", float("nan"))
        dev = o.get("max_rel_dev_vs_rodas5p_1e-8", float("nan"))
        lines.append(f"| {o['row']} | {o['draws']} | {o['compile_s']:.1f} | {o['run_s']:.3f} | "
                     f"{o['ms_per_draw_second']:.1f} | {o['steps']:.0f} ({o['accepted']:.0f}/{o['rejected']:.0f}) | "
                     f"{x:.1f} | {dev:.1e} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--draws", type=int, nargs="+", default=[8, 64])
    ap.add_argument("--t1", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--linsolve", action="store_true", help="time the W solves instead")
    ap.add_argument("--only", nargs="+", default=None, help="run the rows whose name contains one of these")
    ap.add_argument("--reference", type=float, default=None, help="fixed-step reference step (e.g. 2e-6)")
    ap.add_argument("--gradients", action="store_true", help="time forward/reverse gradients instead")
    ap.add_argument("--max-steps", type=int, default=2000, help="step cap of the reverse-mode loop")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; jax {jax.__version__}; "
          f"{os.cpu_count()} CPUs", flush=True)
    if args.linsolve:
        out = bench_linsolve(args)
    elif args.gradients:
        out = bench_gradients(args)
    else:
        out = bench_kernels(args)
        print(table(out))
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(load_before=load, load_after=os.getloadavg(), results=out,
                           command=" ".join(os.sys.argv)), f, indent=1)


if __name__ == "__main__":
    main()
