"""``smcjax merge DIR [--tol METRIC=VALUE ...] [--plot]``: assemble the results of a sharded sweep."""

from __future__ import annotations

import os

from smcjax.cli.options import parse_key_values
from smcjax.plots.sweep import save_sweep_figures
from smcjax.studies.sweep import merge_sweep, print_summary


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "merge", help="assemble results.npz / summary.json of a sweep computed by --shard K/N processes",
        description="Verify every chunk file of the sweep in DIR (configuration hash, chunk index, "
                    "checksum, draws) and write results.npz, metadata.json and summary.json. Exits "
                    "with status 2, listing them, when chunks are missing or invalid.",
    )
    p.add_argument("dir", metavar="DIR", help="the --out folder the shards wrote into")
    p.add_argument("--tol", action="append", metavar="METRIC=VALUE", default=[],
                   help="report the fraction of draws with max_i |METRIC_i| <= VALUE; repeatable")
    p.add_argument("--plot", action="store_true", help="write figures into DIR/figures")
    p.set_defaults(func=merge_command)


def merge_command(args) -> int:
    """``smcjax merge``: merge, print the summary, optionally draw figures."""
    r = merge_sweep(args.dir, tolerances=parse_key_values(args.tol, "--tol"))
    print_summary(r.summary)
    if args.plot:
        for path in save_sweep_figures(r, os.path.join(args.dir, "figures")):
            print(f"wrote {path}")
    print(f"wrote {args.dir}/results.npz, metadata.json, summary.json")
    return 0
