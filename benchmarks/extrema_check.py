"""Accuracy of the adaptive kernel's monitors on the stiff triple pendulum (issue 11's contract).

Two draws (the paper's actual pendulum and all parameters +3 %), matrix SMC with Γ and λ_M from the
command line, Rodas5P at rtol 1e-7 / atol 1e-10 with ``extrema="hermite"`` (the default) and
``extrema="steps"``, against the fixed-step Dormand–Prince 5 kernel at step H (converged reference):
the largest relative deviation of each metric over the two draws.

    python benchmarks/extrema_check.py GAMMA LAMBDA_MAX T1 H
    python benchmarks/extrema_check.py 40 30 10 2e-6      # W2 (about 3 min on 2 cores)
    python benchmarks/extrema_check.py 400 50 3 5e-7      # W3 over 3 s (about 2.5 min)
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("gamma", type=float)
    p.add_argument("lambda_max", type=float)
    p.add_argument("t1", type=float)
    p.add_argument("h", type=float, help="the reference's fixed step")
    args = p.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from smcjax.batch import example_builder, simulate_batch
    from smcjax.batch.adaptive import simulate_adaptive_batch_from_params
    from smcjax.control.controllers import make_controller
    from smcjax.systems import get_example

    ex = get_example("triple-pendulum")
    ctrl = make_controller("matrix-smc", {**ex.gains["matrix-smc"], "gamma": args.gamma,
                                          "lambda_max": args.lambda_max})
    params = {k: jnp.array([v, 1.03 * v]) for k, v in ex.actual_params.items()}
    build = example_builder(ex)
    runs = {}
    for extrema in ("hermite", "steps"):
        t = time.perf_counter()
        runs[extrema] = simulate_adaptive_batch_from_params(build, params, ctrl, t1=args.t1, rtol=1e-7, atol=1e-10,
                                                            method="rodas5p", extrema=extrema)
        print(f"rodas5p extrema={extrema}: {time.perf_counter() - t:.1f} s (incl. compile)", flush=True)
    t = time.perf_counter()
    ref = simulate_batch(build, params, ctrl, t1=args.t1, dt=args.h, method="fixed-step")
    print(f"reference DP5 h={args.h:g}: {time.perf_counter() - t:.1f} s", flush=True)
    for extrema, r in runs.items():
        for key in ("max_abs_error", "max_abs_error_rate", "max_abs_control", "control_cost",
                    "max_uncertainty_inf_norm"):
            a, b = np.asarray(getattr(r.metrics, key)), np.asarray(getattr(ref.metrics, key))
            dev = np.max(np.abs(a - b)) / np.max(np.abs(b))
            print(f"extrema={extrema:8s} {key:26s} max relative deviation {dev:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
