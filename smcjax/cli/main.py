"""The ``smcjax`` command: argument parsing, the exit-status rules, float64.

Every parser is defined in :mod:`smcjax.cli.parsers`, which imports no JAX: the command line is
parsed (and ``--help`` answered) before JAX loads.  Each subcommand's implementation lives in its
own module of this package (``run``, ``sweep``, ``merge``, ``reproduce``, ``tune``, ``worst_case``,
``describe``), imported only when that command runs; it turns the parsed options into plain
settings, calls the library and prints.  Input errors of the library (:class:`smcjax.errors.SmcjaxError`)
exit with status 2 and a one-line message; anything else is a bug and shows its traceback.

Exit status, the same for every command (README: Exit status):

* 0 — done; 1 — a result that failed (a diverged run, a sweep whose every draw diverged, a worst-case
  box with diverged points, no passing sample period) or a full disk (one line: what was kept);
* 2 — refused input (one line naming the option or study-file key and what is allowed);
* 130 — interrupted (Ctrl-C; one line: what was kept and, for a sweep, the ``--resume`` command).
"""

from __future__ import annotations

import errno
import os
import shlex
import sys
from collections.abc import Sequence

from smcjax.cli.parsers import SUBCOMMANDS as SUBCOMMANDS
from smcjax.cli.parsers import build_parser as build_parser
from smcjax.errors import SmcjaxError


def enable_x64() -> None:
    """The command always computes in float64 (the paper's tolerances need it)."""
    import jax  # jax loads after parsing, so that smcjax --help answers at once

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
    import jax  # jax loads after parsing, so that smcjax --help answers at once

    path = compilation_cache_dir()
    if path is not None:
        jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


#: the exit statuses of every command (module docstring)
EXIT_OK, EXIT_FAILED, EXIT_REFUSED, EXIT_INTERRUPTED = 0, 1, 2, 130
#: the errno values that mean "no room left" (a full disk, a quota)
_NO_SPACE = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)}


def _no_space(err: BaseException) -> OSError | None:
    """The ENOSPC/EDQUOT error among ``err`` and the errors it was raised from or during, if any."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, OSError) and err.errno in _NO_SPACE:
            return err
        err = err.__cause__ or err.__context__
    return None


def what_was_kept(args, argv: Sequence[str]) -> str:
    """After an interruption or a full disk: what stays on disk, and how to go on (a sweep: ``--resume``)."""
    out = getattr(args, "resolved_out", None)
    if args.command != "sweep" or out is None:
        return "no result of this command was written; run it again"
    if not os.path.isdir(out):
        return f"nothing was written into {out}; run the command again"
    again = list(argv)
    if not any(a == "--out" or a.startswith("--out=") for a in again):
        again += ["--out", out]
    if getattr(args, "shard", None) is None and "--resume" not in again:
        again.append("--resume")  # a --shard process always continues the chunks of its shard
    return (
        f"the chunks already written in {out} are kept (each one complete and checksummed); continue with: "
        f"smcjax {shlex.join(again)}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; its exit status (module docstring: 0, 1, 2 or 130).

    A :class:`~smcjax.errors.SmcjaxError` (bad input) exits with status 2 and a one-line message;
    Ctrl-C and a full disk print one line (what was kept, how to go on); any other exception is a
    bug and propagates with its traceback.
    """
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    enable_x64()
    enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except SmcjaxError as err:
        parser.exit(EXIT_REFUSED, f"smcjax {args.command}: error: {err}\n")
    except KeyboardInterrupt:
        print(f"smcjax {args.command}: interrupted (Ctrl-C); {what_was_kept(args, argv)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as err:  # noqa: BLE001 - only a full disk is handled here; anything else re-raises
        full = _no_space(err)
        if full is None:
            raise
        where = f" writing {full.filename}" if full.filename else ""
        print(
            f"smcjax {args.command}: error: no space left on the device{where} ({full.strerror}); "
            f"{what_was_kept(args, argv)} once there is room",
            file=sys.stderr,
        )
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
