"""``smcjax worst-case SYSTEM --metric NAME [--controller ... --gain ... --spread ...] [--starts K]
[--steps S] [--budget SIMULATIONS] [--out DIR]``: search the uncertainty box for the worst case."""

from __future__ import annotations

import os
import sys

from smcjax.cli.options import add_problem_options, check_output_dir, parse_key_values, resolve_run_settings
from smcjax.errors import ConfigError
from smcjax.plots.worst_case import save_worst_case_figure
from smcjax.studies.uncertainty import DISTRIBUTIONS
from smcjax.studies.worst_case_search import WORST_CASE_METRICS, check_metric, print_worst_case, worst_case


def add_cli(subparsers) -> None:
    """``smcjax worst-case``: its parser and options."""
    p = subparsers.add_parser(
        "worst-case", help="search the uncertainty box for the worst case (projected gradient ascent)",
        description="Multi-start projected gradient ascent (optax Adam) over the actual-parameter box of "
                    "--spread, maximising --metric; starts from the worst draws of a small sweep plus random "
                    "points, all starts in one batch; the 2^d corners are checked and the worst point is "
                    "re-simulated with a finer reference solver.  Writes worst_case.json and worst_case.png "
                    "into --out.  Exit status 1 when some simulated point of the box diverged.")
    add_problem_options(p)
    p.add_argument("--metric", required=True, metavar="NAME",
                   help=f"the metric to maximise: {', '.join(WORST_CASE_METRICS)}")
    p.add_argument("--spread", action="append", metavar="NAME=FRACTION", default=[],
                   help="relative spread of a parameter, as smcjax sweep (default: the sweep's per system)")
    p.add_argument("--dist", choices=DISTRIBUTIONS, default="uniform",
                   help="uniform: the box is ±spread; normal: the ±3 std support")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial sweep and the random starts")
    p.add_argument("--draws", type=int, default=64, metavar="N",
                   help="draws of the initial sweep that seeds the starts (default 64)")
    p.add_argument("--starts", type=int, default=8, metavar="K", help="ascent starts, one batch (default 8)")
    p.add_argument("--sweep-starts", type=int, default=None, metavar="KS",
                   help="how many starts are the worst sweep draws (default K/2; the rest are random)")
    p.add_argument("--steps", type=int, default=10, metavar="S", help="ascent steps (default 10)")
    p.add_argument("--budget", type=int, default=None, metavar="SIMULATIONS",
                   help="at most this many simulations (one forward run of one draw = 1, one gradient = "
                        "smcjax.studies.worst_case_search.GRADIENT_COST); cuts --steps")
    p.add_argument("--lr", type=float, default=0.3, help="Adam learning rate in box units z in [-1, 1]")
    p.add_argument("--corners", choices=["auto", "yes", "no"], default="auto",
                   help="simulate the 2^d corners too (auto: when 2^d <= 64)")
    p.add_argument("--no-verify", action="store_true", help="skip the reference re-simulation of the worst point")
    p.add_argument("--method", default="auto",
                   help="integration engine: auto (the fixed-step kernel for a fixed step, the adaptive kernel with "
                        "the sweep's method choice for tolerances), fixed-step, adaptive, diffrax, or an adaptive-"
                        "kernel method (rodas5p, dopri5, ...)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="B",
                   help="fixed-step kernel: steps per gradient checkpoint (bounds reverse-mode memory)")
    p.add_argument("--max-steps", type=int, default=None, help="solver step cap per draw")
    p.add_argument("--traj-points", type=int, default=401, help="points of the worst trajectory e(t)")
    p.add_argument("--no-plot", action="store_true", help="do not write worst_case.png")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default worst-case-SYSTEM-CONTROLLER-METRIC)")
    p.set_defaults(func=worst_case_command)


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
        ex, name, s["gains"], metric=metric, spread=parse_key_values(args.spread, "--spread") or None,
        dist=args.dist, fixed=parse_key_values(args.actual, "--actual"), seed=args.seed, starts=args.starts,
        sweep_starts=args.sweep_starts, steps=args.steps, budget=args.budget, sweep_draws=args.draws, lr=args.lr,
        corners={"auto": "auto", "yes": True, "no": False}[args.corners], verify=not args.no_verify,
        settings=s["settings"], method=args.method, checkpoint_every=args.checkpoint_every,
        traj_points=args.traj_points, out=out, callback=_progress)
    print_worst_case(r.report)
    print(f"wrote {os.path.join(out, 'worst_case.json')}")
    if not args.no_plot:
        print(f"wrote {save_worst_case_figure(r.report, out)}")
    return 1 if r.report["diverged_points"] else 0
