"""Layer 8 — the ``smcjax`` command (argparse and printing only; nothing below imports it)."""

from smcjax._io import write_json as write_json
from smcjax.cli.main import build_parser as build_parser
from smcjax.cli.main import main as main
from smcjax.cli.options import SOLVERS as SOLVERS
from smcjax.cli.options import add_problem_options as add_problem_options
from smcjax.cli.options import make_solver as make_solver
from smcjax.cli.options import parse_key_values as parse_key_values
from smcjax.cli.options import resolve_run_settings as resolve_run_settings
