"""The training step's program with the nominal motion in the derivative and held out of it
(``fixed_nominal``, issue 20), side by side.

    python benchmarks/fixed_nominal.py [--system tests/models/arm4.toml] [--t1 0.1] [--draws 2]
                                       [--method auto] [--no-compile] [--out benchmarks/fixed_nominal.json]

The program is what ``smcjax tune SYSTEM`` compiles: ``value_and_grad`` of the tuning loss w.r.t. the
default tuned gains (forward mode on the adaptive kernel).  Per variant: StableHLO operations (the
load-independent size), trace + lowering CPU s, XLA compile CPU and wall s, one run's wall s, the loss
and the largest relative difference of the gradient from the first variant's.  One process; the machine
is shared, so read the ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import resource
import time


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _ops(text: str) -> int:
    return len(re.findall(r"^\s*(?:%\S+ = )?\"?(?:stablehlo|chlo|mhlo|func\.call|call)\b", text, re.M))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--system", default="tests/models/arm4.toml")
    ap.add_argument("--t1", type=float, default=0.1)
    ap.add_argument("--draws", type=int, default=2)
    ap.add_argument("--method", default="auto")
    ap.add_argument("--no-compile", action="store_true", help="count operations only")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from smcjax.studies.tune import training as T
    from smcjax.systems import resolve_system

    ex = resolve_system(a.system)
    name = ex.default_controller
    init = dict(ex.gains[name])
    init["eta"] = max(float(init.get("eta", 1e-3)), 1e-3)  # tune's softplus start
    tuned = tuple(T.DEFAULT_TUNED[name])
    param = T.GainParametrisation(name, tuned, {k: float(v) for k, v in init.items() if k not in tuned}, None)
    theta = T._initial_theta(param, init, (), ex.problem().n)
    d = T.training_defaults(ex, name)
    _, plan = T.training_plan(ex, param.controller(theta), t1=a.t1, inputs=len(tuned), method=a.method,
                              **{k: d[k] for k in ("dt", "rtol", "atol") if k in d})
    print(f"{a.system}: {plan.reason}", flush=True)
    draws = T.sample_draws(ex, a.draws, 0)
    scales = {k: jnp.ones(()) for k in T.LOSS_TERMS}
    rows, ref = [], None
    for fixed in (False, True):
        eng = plan.gradient
        if hasattr(eng, "options"):
            opts = {k: v for k, v in dict(eng.options).items() if k != "fixed_nominal"}
            if fixed:
                opts["fixed_nominal"] = True
            eng = dataclasses.replace(eng, options=tuple(sorted(opts.items())))
        loss = T._scaled_batch_loss(ex, param, T.LossSpec(), sim_kwargs=eng)
        f = jax.jit(eng.value_and_grad(loss, has_aux=True))
        c0 = _cpu()
        low = f.lower(theta, draws, scales)
        row = {"fixed_nominal": fixed, "ops": _ops(low.as_text()), "lower_cpu_s": round(_cpu() - c0, 1)}
        if not a.no_compile:
            c0, w0 = _cpu(), time.perf_counter()
            comp = low.compile()
            row["compile_cpu_s"], row["compile_wall_s"] = round(_cpu() - c0, 1), round(time.perf_counter() - w0, 1)
            jax.block_until_ready(comp(theta, draws, scales))
            w0 = time.perf_counter()
            (value, _), grad = jax.block_until_ready(comp(theta, draws, scales))
            row["run_wall_s"] = round(time.perf_counter() - w0, 3)
            g = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(grad)])
            row["loss"] = float(value)
            row["grad"] = g.tolist()
            if ref is not None:
                row["grad_max_rel_diff"] = float(np.max(np.abs(g - ref) / np.maximum(np.abs(ref), 1e-300)))
            ref = g
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = rows[0]
    for k in ("ops", "lower_cpu_s", "compile_cpu_s"):
        if k in base:
            print(f"{k}: {base[k]} -> {rows[1][k]}  ({base[k] / max(rows[1][k], 1e-9):.2f}x)")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"system": a.system, "t1": a.t1, "draws": a.draws, "reason": plan.reason, "rows": rows}, fh,
                      indent=1)


if __name__ == "__main__":
    main()
