"""Layer 8 — the ``smcjax`` command (argparse and printing only; nothing below imports it).

``smcjax.cli.main`` (and :func:`build_parser`) import no JAX; the helpers re-exported here from
:mod:`smcjax.cli.options` load JAX and are imported on first use (module ``__getattr__``), so that
``smcjax --help`` answers before JAX loads.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from smcjax._io import write_json as write_json
from smcjax.cli.main import build_parser as build_parser
from smcjax.cli.main import main as main
from smcjax.cli.parsers import add_problem_options as add_problem_options

if TYPE_CHECKING:  # the explicit re-exports, for type checkers; loaded lazily below
    from smcjax.cli.options import SOLVERS as SOLVERS
    from smcjax.cli.options import make_solver as make_solver
    from smcjax.cli.options import parse_key_values as parse_key_values
    from smcjax.cli.options import resolve_run_settings as resolve_run_settings

#: name -> the module it is re-exported from, imported on first access
_LAZY = {"SOLVERS": "smcjax.cli.options", "make_solver": "smcjax.cli.options",
         "parse_key_values": "smcjax.cli.options", "resolve_run_settings": "smcjax.cli.options"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'smcjax.cli' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


__all__ = ["SOLVERS", "add_problem_options", "build_parser", "main", "make_solver", "parse_key_values",
           "resolve_run_settings", "write_json"]
