"""``smcjax reproduce [--out DIR] [--quick] [--no-figures]``: the paper's Sect. 4 with verdicts."""

from __future__ import annotations

from smcjax.cli.options import check_output_dir
from smcjax.plots.paper import paper_figures
from smcjax.studies.reproduce import Settings, reproduce


def reproduce_command(args) -> int:
    """``smcjax reproduce``: every run of Sect. 4, the claims and their verdicts, written to ``--out``."""
    check_output_dir(args.out, "--out")
    settings = Settings.quick() if args.quick else Settings.full()
    reproduce(args.out, settings, figures=None if args.no_figures else paper_figures)
    return 0
