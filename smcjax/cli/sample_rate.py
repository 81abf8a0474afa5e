"""``smcjax sample-rate SYSTEM [--controller NAME] [--gain K=V] [--spread NAME=F] [--draws N] [--t1 T]
[--factor F] [--out DIR] [implementation options]``: the largest sample period at which the controller
still works over the draws (issue 21; :mod:`smcjax.studies.sample_rate`)."""

from __future__ import annotations

import json
import os
import sys

import jax.numpy as jnp

from smcjax._io import write_json
from smcjax.batch import example_builder
from smcjax.cli.implementation_options import implementation_from_args, sub_step
from smcjax.cli.options import check_output_dir, parse_key_values, resolve_run_settings
from smcjax.cli.parsers import SAMPLE_RATE_DRAWS
from smcjax.errors import ConfigError
from smcjax.plots.sample_rate import sample_rate_figure
from smcjax.studies.sample_rate import DEFAULT_START, find_max_sample_period
from smcjax.studies.uncertainty import UncertaintySet, default_spread


def _draws(args, ex):
    spread = parse_key_values(args.spread, "--spread")
    if not spread and args.draws is None:
        return None, None
    n = SAMPLE_RATE_DRAWS if args.draws is None else args.draws
    if n < 1:
        raise ConfigError(f"--draws must be >= 1, got {n}")
    center = {**ex.nominal_params, **parse_key_values(args.actual, "--actual")}
    uset = UncertaintySet(ex.actual_keys, center, spread or default_spread(ex), args.dist)
    return uset, uset.sample(args.seed, range(n))


def sample_rate_command(args) -> int:
    """``smcjax sample-rate``: exit status 0 (1 when no tried period passes for every draw)."""
    check_output_dir(args.out, "--out")  # a write probe, before any compute
    if args.draws is not None and args.draws < 1:
        raise ConfigError(f"--draws must be >= 1, got {args.draws}")
    if getattr(args, "continuous", False):
        raise ConfigError("--continuous: smcjax sample-rate searches the sampled loop's period; it has no "
                          "continuous mode (its continuous reference is computed anyway)")
    start = args.sample_period if args.sample_period is not None else DEFAULT_START
    args.sample_period = start
    implementation = implementation_from_args(args)
    s = resolve_run_settings(args)
    ex, settings = s["example"], s["settings"]
    implementation.check_dimension(s["problem"].n)
    uset, params = _draws(args, ex)
    if params is None:
        params = {k: [float(v)] for k, v in s["actual"].items()}
    params = {k: jnp.asarray(v, float) for k, v in params.items()}
    ckw = settings.simulate_kwargs()
    print(f"{ex.name} / {s['controller_name']}: {len(next(iter(params.values())))} draw(s), t1={settings.t1:g} s, "
          f"continuous reference {settings.describe()}, factor {args.factor:g}", flush=True)

    def progress(rec):
        print(f"  Ts={rec['sample_period']:.4g} s: {rec['passed']}/{rec['draws']} pass "
              f"(95% CI [{rec['ci95'][0]:.3f}, {rec['ci95'][1]:.3f}]), max|e| max={rec['max_abs_error']['max']:.3g}"
              f"  ({rec['wall_time_s']:.1f} s)", flush=True)

    res = find_max_sample_period(example_builder(ex), params, s["controller"], t1=settings.t1, dt=sub_step(settings),
                                 solver=settings.diffrax_solver(), continuous_kwargs=ckw,
                                 implementation=implementation, factor=args.factor, start=start,
                                 rtol=args.bisection_rtol, progress=progress)
    out = {"system": ex.name, "controller": s["controller_name"], "gains": s["gains"],
           "uncertainty": None if uset is None else uset.to_dict(),
           "draws": {"count": len(res.per_draw_lower), "seed": args.seed if uset is not None else None,
                     "params": {k: [float(x) for x in v] for k, v in params.items()}},
           "implementation": implementation.to_dict() | {"sample_period": "varied"},
           "continuous": settings.to_dict(), **res.to_dict()}
    if res.max_sample_period is None:
        print("  no tried sample period passed for every draw", file=sys.stderr)
    else:
        print(f"max_sample_period = {res.max_sample_period:.4g} s ({1 / res.max_sample_period:.4g} Hz); first failing "
              f"{res.first_failing_period if res.first_failing_period is None else f'{res.first_failing_period:.4g} s'}"
              f"; {res.evaluations} evaluations, {res.wall_time_s:.1f} s")
    if args.out is not None:
        os.makedirs(args.out, exist_ok=True)
        write_json(os.path.join(args.out, "sample_rate.json"), out)
        sample_rate_figure(json.loads(json.dumps(out, default=float)), os.path.join(args.out, "sample_rate.png"))
        print(f"wrote {os.path.join(args.out, 'sample_rate.json')} and sample_rate.png")
    return 0 if res.max_sample_period is not None else 1
