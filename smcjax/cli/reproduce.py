"""``smcjax reproduce [--out DIR] [--quick] [--no-figures]``: the paper's Sect. 4 with verdicts."""

from __future__ import annotations

from smcjax.cli.options import check_output_dir
from smcjax.plots.paper import paper_figures
from smcjax.studies.reproduce import Settings, reproduce


def add_cli(subparsers) -> None:
    """``smcjax reproduce [--out DIR] [--quick]``."""
    p = subparsers.add_parser("reproduce", help="regenerate every figure of Sect. 4, Table 1 and "
                                                "REPORT.md with verdicts per claim")
    p.add_argument("--out", default="paper-reproduction", metavar="DIR",
                   help="output folder (default: paper-reproduction)")
    p.add_argument("--quick", action="store_true",
                   help="shorter horizons (spherical 3 s, triple 2 s): a few minutes on 2 cores")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG files")
    p.set_defaults(func=reproduce_command)


def reproduce_command(args) -> int:
    """``smcjax reproduce``: every run of Sect. 4, the claims and their verdicts, written to ``--out``."""
    check_output_dir(args.out, "--out")
    settings = Settings.quick() if args.quick else Settings.full()
    reproduce(args.out, settings, figures=None if args.no_figures else paper_figures)
    return 0
