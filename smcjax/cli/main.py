"""The ``smcjax`` command: argument parsing, the exit-status rules, float64.

Each subcommand lives in its own module of this package (``run``, ``sweep``, ``tune``,
``reproduce``) with ``add_cli(subparsers)``; it turns the parsed options into plain settings,
calls the library and prints.  Input errors of the library (:class:`smcjax.errors.SmcjaxError`)
exit with status 2 and a one-line message; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

import jax

from smcjax.cli import merge, reproduce, run, sample_rate, sweep, tune, worst_case
from smcjax.errors import SmcjaxError

#: the subcommand modules, in the order of ``smcjax --help``
SUBCOMMANDS = (run, sweep, merge, reproduce, tune, worst_case, sample_rate)


def build_parser() -> argparse.ArgumentParser:
    """The ``smcjax`` parser with one subparser per module of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="smcjax",
        description="FECM reference control + continuous sliding-mode compensators (Cho et al. 2018)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for mod in SUBCOMMANDS:
        mod.add_cli(sub)
    return parser


def enable_x64() -> None:
    """The command always computes in float64 (the paper's tolerances need it)."""
    jax.config.update("jax_enable_x64", True)


def compilation_cache_dir() -> str | None:
    """Where the command keeps JAX's persistent compilation cache (``None``: off).

    ``SMCJAX_CACHE_DIR`` (``""`` or ``off`` disables it), else JAX's own ``JAX_COMPILATION_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/smcjax/jax`` (default ``~/.cache/smcjax/jax``).  A second run of the same
    set-up then loads its compiled programs instead of compiling again.
    """
    own = os.environ.get("SMCJAX_CACHE_DIR")
    if own is not None:
        return None if own.strip().lower() in ("", "off", "0", "none") else own
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "smcjax", "jax")


def enable_compilation_cache() -> str | None:
    """Turn JAX's persistent compilation cache on for this process (see :func:`compilation_cache_dir`)."""
    path = compilation_cache_dir()
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; its exit status (0, or 1 for a diverged run).

    A :class:`~smcjax.errors.SmcjaxError` (bad input) exits with status 2 and a one-line message;
    any other exception is a bug and propagates with its traceback.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    enable_x64()
    enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except SmcjaxError as err:
        parser.exit(2, f"smcjax {args.command}: error: {err}\n")


if __name__ == "__main__":
    sys.exit(main())
