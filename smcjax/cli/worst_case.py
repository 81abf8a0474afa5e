"""``smcjax worst-case SYSTEM --metric NAME [--controller ... --gain ... --spread ...] [--starts K]
[--steps S] [--budget SIMULATIONS] [--out DIR]``: search the uncertainty box for the worst case."""

from __future__ import annotations

import os
import sys

from smcjax.cli.implementation_options import implementation_from_args
from smcjax.cli.options import check_output_dir, parse_key_values, parse_spread, resolve_run_settings
from smcjax.errors import ConfigError
from smcjax.plots.worst_case import save_worst_case_figure
from smcjax.studies.worst_case_search import check_metric, print_worst_case, worst_case


def _progress(step: int, values) -> None:
    finite = [v for v in values if v == v]  # NaN (a diverged start) is left out
    print(f"  step {step:3d}: worst of the starts {max(finite) if finite else float('nan'):.6g}",
          file=sys.stderr, flush=True)


def worst_case_command(args) -> int:
    """``smcjax worst-case``: search, print the worst point and the checks, write JSON and figure.

    Options are checked before any simulation (a bad --metric exits 2 naming the allowed ones).
    """
    metric = check_metric(args.metric)
    if args.traj_points < 2:
        raise ConfigError(f"--traj-points must be >= 2, got {args.traj_points}")
    s = resolve_run_settings(args)  # controller, gains, solver settings; step guard over the box (--draws)
    ex, name = s["example"], s["controller_name"]
    out = args.out or f"worst-case-{ex.name}-{name}-{metric}"
    check_output_dir(out, "--out")
    r = worst_case(
        ex, name, s["gains"], metric=metric, spread=parse_spread(args.spread) or None,
        dist=args.dist, fixed=parse_key_values(args.actual, "--actual"), seed=args.seed, starts=args.starts,
        sweep_starts=args.sweep_starts, steps=args.steps, budget=args.budget, sweep_draws=args.draws, lr=args.lr,
        corners={"auto": "auto", "yes": True, "no": False}[args.corners], verify=not args.no_verify,
        settings=s["settings"], method=args.method, checkpoint_every=args.checkpoint_every,
        traj_points=args.traj_points, out=out, callback=_progress, implementation=implementation_from_args(args))
    print_worst_case(r.report)
    print(f"wrote {os.path.join(out, 'worst_case.json')}")
    if not args.no_plot:
        print(f"wrote {save_worst_case_figure(r.report, out)}")
    return 1 if r.report["diverged_points"] else 0
