"""``smcjax worst-case SYSTEM --metric NAME [--controller ... --gain ... --spread ...] [--starts K]
[--steps S] [--budget SIMULATIONS] [--out DIR]``: search the uncertainty box for the worst case."""

from __future__ import annotations

import math
import os
import sys
import types

from smcjax.cli.implementation_options import implementation_from_args
from smcjax.cli.options import check_output_dir, parse_key_values, parse_spread, resolve_run_settings
from smcjax.errors import ConfigError
from smcjax.plots.worst_case import save_worst_case_figure
from smcjax.studies.worst_case_search import check_metric, print_worst_case, worst_case
from smcjax.studies.worst_case_search.search import DEFAULT_STARTS, DEFAULT_SWEEP_DRAWS


def _progress(step: int, values) -> None:
    finite = [v for v in values if v == v]  # NaN (a diverged start) is left out
    print(f"  step {step:3d}: worst of the starts {max(finite) if finite else float('nan'):.6g}",
          file=sys.stderr, flush=True)


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


#: the files a worst-case search writes into --out (a folder holding them is not overwritten)
RESULT_FILES = ("worst_case.json", "worst_case.png")


def check_search_options(args) -> None:
    """The search's counts and sizes, checked (and named) before the system is loaded; never clipped."""
    checks = [("--steps", args.steps, 0), ("--traj-points", args.traj_points, 2)]
    checks += [(o, v, 1) for o, v in (("--starts", args.starts), ("--draws", args.draws), ("--budget", args.budget),
                                      ("--checkpoint-every", args.checkpoint_every),
                                      ("--max-steps", args.max_steps)) if v is not None]
    for option, value, low in checks:
        if value < low:
            raise ConfigError(f"{option} must be an integer >= {low}, got {value}")
    starts = DEFAULT_STARTS if args.starts is None else args.starts
    draws = DEFAULT_SWEEP_DRAWS if args.draws is None else args.draws
    if args.sweep_starts is not None and not 0 <= args.sweep_starts <= min(starts, draws):
        raise ConfigError(f"--sweep-starts must be an integer in [0, min(--starts, --draws)] = "
                          f"[0, {min(starts, draws)}], got {args.sweep_starts}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        raise ConfigError(f"--lr must be a finite number > 0, got {args.lr}")


def check_result_folder(out: str) -> None:
    """Refuse an --out that already holds a worst-case result (as ``smcjax sweep`` refuses a sweep folder)."""
    held = [f for f in RESULT_FILES if os.path.exists(os.path.join(out, f))]
    if held:
        raise ConfigError(f"--out {out} already holds a worst-case result ({', '.join(held)}); choose another "
                          f"--out, or remove those files to replace it")


def worst_case_command(args) -> int:
    """``smcjax worst-case``: search, print the worst point and the checks, write JSON and figure.

    Options are checked before any simulation (a bad --metric exits 2 naming the allowed ones).
    """
    metric = check_metric(args.metric)
    check_search_options(args)
    spread = parse_spread(args.spread) or None
    parse_key_values(args.actual, "--actual")
    # controller, gains, solver settings; the step guard over the box of the sweep's draws
    s = resolve_run_settings(types.SimpleNamespace(**{**vars(args), "draws": args.draws or DEFAULT_SWEEP_DRAWS}))
    ex, name = s["example"], s["controller_name"]
    out = args.out or f"worst-case-{ex.name}-{name}-{metric}"
    check_result_folder(out)
    check_output_dir(out, "--out")
    r = worst_case(
        ex, name, s["gains"], metric=metric, spread=spread,
        dist=args.dist, fixed=parse_key_values(args.actual, "--actual"), seed=args.seed, starts=args.starts,
        sweep_starts=args.sweep_starts, steps=args.steps, budget=args.budget, sweep_draws=args.draws, lr=args.lr,
        corners={"auto": "auto", "yes": True, "no": False}[args.corners], verify=not args.no_verify,
        settings=s["settings"], method=args.method, checkpoint_every=args.checkpoint_every,
        traj_points=args.traj_points, out=out, callback=_progress, implementation=implementation_from_args(args),
        log=_log)
    print_worst_case(r.report)
    print(f"wrote {os.path.join(out, 'worst_case.json')}")
    if not args.no_plot:
        print(f"wrote {save_worst_case_figure(r.report, out)}")
    return 1 if r.report["diverged_points"] else 0
