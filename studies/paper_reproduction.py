"""Regenerate every figure of Sect. 4, Table 1, results.json and REPORT.md (Cho et al. 2018).

    python studies/paper_reproduction.py [--out DIR] [--quick]

A thin wrapper around :func:`smcjax.studies.reproduce.reproduce` (the same as ``smcjax reproduce``).
"""

from __future__ import annotations

import argparse
import sys

import jax

from smcjax.plots.paper import paper_figures
from smcjax.studies.reproduce import Settings, reproduce


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="paper-reproduction", metavar="DIR")
    p.add_argument("--quick", action="store_true", help="shorter horizons (a few minutes)")
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as `smcjax reproduce`: the paper's tolerances need float64
    reproduce(args.out, Settings.quick() if args.quick else Settings.full(),
              figures=None if args.no_figures else paper_figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
