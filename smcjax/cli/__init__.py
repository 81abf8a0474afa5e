"""Layer 8 — the ``smcjax`` command (argparse and printing only; nothing below imports it)."""

from smcjax.cli.main import build_parser as build_parser
from smcjax.cli.main import main as main
