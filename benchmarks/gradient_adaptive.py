"""Benchmark: gradients through the per-draw adaptive kernel (issue 11) and the tuning step, old vs new path.

Default mode — one tuning step's ``value_and_grad`` on the adaptive kernel against its forward run.
The loss is :func:`smcjax.studies.tune.make_batch_loss` (default :class:`~smcjax.studies.tune.LossSpec`:
normalised ISE + the ΔE ≤ ΔE(paper) penalty, Eq. (58)) of N uncertain draws (``sample_draws(system, N, 0)``)
at the paper's gains, w.r.t. the 4 tuned gains θ = (b, k, ε, η) (:data:`~smcjax.studies.tune.DEFAULT_TUNED`),
simulated by ``simulate_batch(method="adaptive", adaptive_method="rodas5p", rtol=1e-7, atol=1e-10)``
over ``--t1`` (Rodas5P is what the step-stability guard picks for both paper systems at these gains).
Rows (all in this one process, one after the other; compare rows of one run):

* ``forward``                      ``jax.jit(loss)`` (a ``lax.while_loop``);
* ``reverse, before``              ``value_and_grad`` with ``gradients="reverse", max_steps=2000`` and
                                   equinox's default of ⌊√(2·2000)⌋ = 62 checkpoints (the set-up of the
                                   13-14x measured in session 3);
* ``reverse, after``               ``gradients="reverse"`` with the kernel's defaults (``max_steps`` 1e7,
                                   ``checkpoints`` = :func:`smcjax.batch.adaptive.default_checkpoints`:
                                   128 stored loop states, fewer where they exceed 256 MiB);
* ``forward mode (jacfwd)``        ``GradientPlan.value_and_grad`` with ``gradients="forward"``: one
                                   ``jax.jacfwd`` over the 4 gains (4 tangents) through the plain loop.

Per row: compile (``lower().compile()``), the median of ``--repeats`` timed calls after a warm-up call (the
rows' calls interleaved round-robin, so that a load change on the shared machine hits every row alike), the
ratio to the forward row, XLA's temp buffers (``memory_analysis``), and the largest relative difference of
each gradient from the ``reverse, after`` row.

``--tune-step``: the tuning step (``value_and_grad`` of the batch loss, 4 gains) on the old path
(``method="diffrax"``: ``jax.vmap(simulate)`` + ``RecursiveCheckpointAdjoint``) and on the engine
``smcjax tune`` now picks (:func:`smcjax.studies.tune.training_plan`), for the same set-up per system:
spherical DP5 h = 2e-4 (the fixed-step kernel) and triple pendulum with ``--triple-old-dt`` (the old training
default, DP5 h = 1e-5) against the new default (adaptive, Rodas5P, rtol 1e-7), both over ``--t1``.

    python benchmarks/gradient_adaptive.py --draws 8 64 --t1 1 --json benchmarks/gradient_adaptive.json
    python benchmarks/gradient_adaptive.py --tune-step --draws 8 --t1 0.2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from smcjax.batch.dispatch import plan_gradients  # noqa: E402
from smcjax.studies.tune import (  # noqa: E402
    DEFAULT_TUNED,
    GainParametrisation,
    LossSpec,
    make_batch_loss,
    reference_scales,
    sample_draws,
    training_plan,
)
from smcjax.systems import get_example  # noqa: E402

RTOL, ATOL = 1e-7, 1e-10


def _setup(system, n):
    ex = get_example(system)
    name = ex.default_controller
    gains = dict(ex.gains[name])
    tuned = DEFAULT_TUNED[name]
    param = GainParametrisation(name, tuned, {k: v for k, v in gains.items() if k not in tuned})
    theta = param.theta({k: gains[k] for k in tuned})
    return ex, name, gains, param, theta, sample_draws(system, n, seed=0)


def _compile(fn, args):
    """(compiled, compile seconds, first output, XLA temp MB)."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t
    out = jax.block_until_ready(compiled(*args))
    try:
        temp = compiled.memory_analysis().temp_size_in_bytes / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        temp = None
    return compiled, compile_s, out, temp


def _interleaved(compiled, args, repeats):
    """Median seconds per call of each compiled function, timed round-robin (one call of each per
    round) so that a load change on the shared machine hits every row alike."""
    runs = [[] for _ in compiled]
    for _ in range(repeats):
        for i, c in enumerate(compiled):
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            runs[i].append(time.perf_counter() - t)
    return runs


def _grad_of(out):
    (value, aux), grad = out
    return float(value), {k: np.asarray(v, dtype=float) for k, v in grad.items()}, int(np.sum(aux["diverged"]))


def _rel(a, b):
    return max(float(np.max(np.abs(a[k] - b[k])) / (np.max(np.abs(b[k])) + 1e-300)) for k in b)


def bench_adaptive(system, n, t1, repeats):
    ex, name, gains, param, theta, p = _setup(system, n)
    base = dict(t1=t1, dt=None, rtol=RTOL, atol=ATOL, method="adaptive", adaptive_method="rodas5p")
    scales = reference_scales(system, name, gains, p, base)
    variants = [
        ("forward", base, None),
        ("reverse, before (max_steps=2000, 62 checkpoints)", {**base, "gradients": "reverse", "max_steps": 2000,
                                                             "checkpoints": 62}, "reverse"),
        ("reverse, after (defaults)", {**base, "gradients": "reverse"}, "reverse"),
        ("forward mode (jacfwd, 4 gains)", base, "forward"),
    ]
    rows, compiled = [], []
    for label, kw, mode in variants:
        loss = make_batch_loss(system, param, LossSpec(), scales, sim_kwargs=kw)
        if mode is None:
            fn = loss
        else:
            plan = plan_gradients({k: v for k, v in kw.items() if k not in ("method", "gradients")},
                                  engine="adaptive", gradients=mode)
            fn = plan.value_and_grad(loss, has_aux=True)
        c, comp, out, temp = _compile(fn, (theta, p))
        compiled.append(c)
        row = dict(system=system, draws=n, t1=t1, mode=label, compile_s=comp, xla_temp_mb=temp)
        if mode is not None:
            row["loss"], row["grad"], row["diverged"] = _grad_of(out)
        rows.append(row)
        print(f"  {system} N={n:3d} {label:52s} compile {comp:6.1f} s  XLA temp "
              f"{temp if temp is None else round(temp, 1)} MB", flush=True)
    for r, runs in zip(rows, _interleaved(compiled, (theta, p), repeats), strict=True):
        r["runs_s"], r["run_s"] = runs, statistics.median(runs)
    ref = rows[2]["grad"]
    for r in rows:
        r["x_forward"] = r["run_s"] / rows[0]["run_s"]
        print(f"  {system} N={n:3d} {r['mode']:52s} run {r['run_s']:7.3f} s  ({r['x_forward']:.2f}x forward)",
              flush=True)
        if "grad" in r:
            r["grad_rel_diff_vs_reverse_after"] = _rel(r["grad"], ref)
            r["grad"] = {k: v.tolist() for k, v in r["grad"].items()}
    return rows


def bench_tune_step(system, n, t1, repeats, triple_old_dt):
    ex, name, gains, param, theta, p = _setup(system, n)
    inputs = sum(int(np.size(v)) for v in theta.values())
    ctrl = param.controller(theta)
    if system == "triple-pendulum":
        new_setup = dict(rtol=RTOL, atol=ATOL, dt=None)
        old_setup = dict(dt=triple_old_dt)
    else:
        new_setup = old_setup = dict(dt=2e-4)
    rows, compiled = [], []
    for label, setup, method in (("old: diffrax", old_setup, "diffrax"), ("new: tune's engine", new_setup, "auto")):
        _, plan = training_plan(ex, ctrl, t1=t1, method=method, inputs=inputs, **setup)
        scales = reference_scales(system, name, gains, p, plan.forward)
        loss = make_batch_loss(system, param, LossSpec(), scales, sim_kwargs=plan.gradient)
        c, comp, out, temp = _compile(plan.value_and_grad(loss, has_aux=True), (theta, p))
        compiled.append(c)
        value, grad, div = _grad_of(out)
        rows.append(dict(system=system, draws=n, t1=t1, path=label, setup=setup, engine=plan.to_dict(),
                         compile_s=comp, xla_temp_mb=temp, loss=value, diverged=div,
                         grad={k: v.tolist() for k, v in grad.items()}))
        print(f"  {system} N={n:3d} {label:20s} {plan.engine}/{plan.method}/{plan.gradients} {setup}: "
              f"compile {comp:6.1f} s  XLA temp {temp if temp is None else round(temp, 1)} MB", flush=True)
    for r, runs in zip(rows, _interleaved(compiled, (theta, p), repeats), strict=True):
        r["runs_s"], r["run_s"] = runs, statistics.median(runs)
        print(f"  {system} N={n:3d} {r['path']:20s} step {r['run_s']:7.3f} s", flush=True)
    rows[1]["speedup_vs_old"] = rows[0]["run_s"] / rows[1]["run_s"]
    print(f"  {system}: new step {rows[1]['speedup_vs_old']:.1f}x faster than the old one", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--systems", nargs="+", default=["triple-pendulum", "spherical-pendulum"])
    ap.add_argument("--draws", nargs="+", type=int, default=[8, 64])
    ap.add_argument("--t1", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tune-step", action="store_true", help="old vs new tuning-step path instead")
    ap.add_argument("--triple-old-dt", type=float, default=1e-5, help="--tune-step: the old triple training step")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    print(f"load average at start: {os.getloadavg()}", flush=True)
    rows = []
    for system in a.systems:
        for n in a.draws:
            rows += (bench_tune_step(system, n, a.t1, a.repeats, a.triple_old_dt) if a.tune_step
                     else bench_adaptive(system, n, a.t1, a.repeats))
    print()
    if not a.tune_step:
        print("ratios to the forward run (value_and_grad / forward):")
        for r in rows:
            extra = (f"; gradient vs reverse-after {r['grad_rel_diff_vs_reverse_after']:.1e}"
                     if "grad_rel_diff_vs_reverse_after" in r else "")
            print(f"  {r['system']:18s} N={r['draws']:3d} {r['mode']:52s} {r['x_forward']:6.2f}x{extra}")
    print(f"load average at end: {os.getloadavg()}; total wall {time.perf_counter() - t0:.0f} s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(dict(args=vars(a), rows=rows, load_end=os.getloadavg()), f, indent=1)
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
