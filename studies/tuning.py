"""Study: gradient-based gain tuning for both paper systems, judged on held-out draws.

    python studies/tuning.py --out studies/out/tuning [--systems spherical-pendulum triple-pendulum]
                             [--quick]

For each system: tune the paper's controller (spherical: diag-smc Eq. (38); triple: matrix-smc
Eq. (47)) on a small batch of uncertain draws with Adam, on a SHORT horizon (the backward pass
through the checkpointed adjoint costs several forward passes), with an effort constraint
ΔE ≤ ΔE(paper) (Eq. (58)) and a cap on the s-gain c (integrator stability; see smcjax.studies.tune);
then compare the paper's gains with the tuned ones on held-out draws (another seed):

* spherical pendulum: train 8 draws, t1 = 1 s, fixed dt = 2e-4 (Dormand–Prince 5; h·c/m_a ≤ 2.5
  with c ≤ 5e4, m_a ≥ 4 kg); held-out 16 draws on the paper's full set-up (10 s, dt = 1e-4).
* triple pendulum (stiff, slow: ~11 s per 10 s adaptive trajectory): train 4 draws, t1 = 0.2 s,
  fixed dt = 1e-5; held-out 8 draws on t1 = 2 s adaptive (rtol 1e-8, atol 1e-12), NOT 10 s.

Outputs per system in OUT/SYSTEM/: tuning.json, loss_curve.png, error_bands.png, and OUT/summary.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

from smcjax.plots.tuning import save_tuning_figures
from smcjax.studies.tune import LossSpec
from smcjax.studies.tune.evaluation import tune_and_evaluate

SETTINGS = {
    "spherical-pendulum": dict(
        controller="diag-smc", draws=8, steps=40, lr=0.1, t1=1.0, dt=2e-4, max_s_gain=5e4,
        heldout_draws=16, heldout_sim=None),
    "triple-pendulum": dict(
        controller="matrix-smc", draws=4, steps=12, lr=0.1, t1=0.2, dt=1e-5, max_s_gain=1.5e5,
        heldout_draws=8, heldout_sim=dict(t1=2.0)),
}
QUICK = {
    "spherical-pendulum": dict(draws=2, steps=3, t1=0.2, heldout_draws=2, heldout_sim=dict(t1=0.5)),
    "triple-pendulum": dict(draws=2, steps=2, t1=0.02, heldout_draws=2, heldout_sim=dict(t1=0.05)),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="studies/out/tuning")
    ap.add_argument("--systems", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="tiny settings (smoke test)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    lines = ["# Gain tuning study", ""]
    for system in args.systems:
        cfg = dict(SETTINGS[system])
        if args.quick:
            cfg.update(QUICK[system])
        controller = cfg.pop("controller")
        out = os.path.join(args.out, system)
        print(f"== {system} / {controller}: {cfg}", flush=True)
        t0 = time.perf_counter()
        rep = tune_and_evaluate(
            system, controller, out=out, seed=args.seed,
            loss=LossSpec(weights={"ise": 1.0}, effort_limit=1.0),
            log=lambda s: print(s, flush=True), figures=save_tuning_figures, **cfg)
        wall = time.perf_counter() - t0
        h = rep["heldout"]
        b, a = h["initial"]["metrics"], h["tuned"]["metrics"]
        tr = rep["training"]
        lines += [
            f"## {system} / {controller}",
            f"- training: {tr['draws']} draws (seed {tr['seed']}), t1 = {tr['t1']} s, dt = {tr['dt']}, "
            f"{tr['steps']} Adam steps (lr {tr['lr']}), {tr['seconds_per_step']:.2f} s/step, "
            f"compile {tr['compile_seconds']:.1f} s, peak RSS {tr['peak_rss_mb']:.0f} MB, "
            f"XLA temp {tr['xla_temp_mb'] or float('nan'):.1f} MB; total wall {wall:.0f} s",
            f"- training loss {rep['loss_curve'][0]['loss']:.4g} -> "
            f"{min(x['loss'] for x in rep['loss_curve'] if x['accepted']):.4g}",
            f"- held-out: {h['draws']} draws (seed {h['seed']}), sim {h['sim']}",
            "| gains | ISE mean | ISE CVaR | max|e| max | ΔE mean | TV mean | diverged |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, m in (("paper", b), ("tuned", a)):
            lines.append(
                f"| {label} | {m['ise']['mean']:.4g} | {m['ise']['cvar']:.4g} | "
                f"{m['max_error']['max']:.4g} | {m['effort']['mean']:.5g} | "
                f"{m['chattering']['mean']:.4g} | {h['initial' if label == 'paper' else 'tuned']['diverged_draws']} |")
        lines += [f"- tuned gains: {json.dumps(rep['gains'])}", f"- `{rep['run_command']}`", ""]
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "summary.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
