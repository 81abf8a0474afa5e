"""``smcjax merge DIR [--tol METRIC=VALUE ...] [--plot]``: assemble the results of a sharded sweep."""

from __future__ import annotations

import os

from smcjax.cli.options import parse_key_values
from smcjax.cli.sweep import every_draw_diverged
from smcjax.plots.sweep import save_sweep_figures
from smcjax.studies.sweep import merge_sweep, print_summary


def merge_command(args) -> int:
    """``smcjax merge``: merge, print the summary, optionally draw figures."""
    r = merge_sweep(args.dir, tolerances=parse_key_values(args.tol, "--tol"))
    print_summary(r.summary)
    if args.plot:
        for path in save_sweep_figures(r, os.path.join(args.dir, "figures")):
            print(f"wrote {path}")
    print(f"wrote {args.dir}/results.npz, metadata.json, summary.json")
    return every_draw_diverged(r.summary)
