"""The studies' in-process caches of compiled programs, keyed by content, and compile timing.

A sweep's chunk evaluator, the worst-case objective and robust tuning's inner search each compile
once per set-up and are reused while the set-up is unchanged; their keys hold the system's content
(:func:`~smcjax.systems.system_key`) and the engine (:func:`~smcjax.batch.engine.engine_key`),
never a bare name, so an edited study file gets a new program.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Hashable
from typing import Any


class ProgramCache:
    """At most ``size`` compiled objects by key; the oldest is dropped when a new one arrives."""

    def __init__(self, size: int = 8):
        self.size = int(size)
        self._items: dict[Hashable, Any] = {}

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """The object stored under ``key``, or ``make()`` stored there (and returned)."""
        if key not in self._items:
            if len(self._items) >= self.size:
                self._items.pop(next(iter(self._items)))
            self._items[key] = make()
        return self._items[key]

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        self._items.clear()


#: seconds between the "still compiling" lines of :func:`announced_compile`
HEARTBEAT_S = 30.0


@contextlib.contextmanager
def announced_compile(log: Callable[[str], None] | None, what: str, *, every: float = HEARTBEAT_S):
    """Announce a compile: a line when it starts, one every ``every`` seconds while it runs
    (``still compiling ...: 60 s``; XLA's compiles of a robot's closed loop take minutes and print
    nothing), and one when it ends.  Yields a dict whose ``"seconds"`` is set on exit."""
    timing: dict[str, float] = {}
    stop = threading.Event()
    t = time.perf_counter()
    if log is not None:
        log(f"compiling {what} ...")

        def beat():
            while not stop.wait(every):
                log(f"  still compiling {what}: {time.perf_counter() - t:.0f} s")

        threading.Thread(target=beat, daemon=True, name="smcjax-compile-heartbeat").start()
    try:
        yield timing
    finally:
        stop.set()
        timing["seconds"] = time.perf_counter() - t
    if log is not None:
        log(f"compiled {what} in {timing['seconds']:.1f} s")


def timed_compile(jitted, *args, log: Callable[[str], None] | None = None, what: str = "program"):
    """``jitted.lower(*args).compile()`` and its wall time in seconds; with ``log``, the lines of
    :func:`announced_compile` (start, a heartbeat on long compiles, end)."""
    with announced_compile(log, what) as timing:
        compiled = jitted.lower(*args).compile()
    return compiled, timing["seconds"]


__all__ = ["HEARTBEAT_S", "ProgramCache", "announced_compile", "timed_compile"]
