"""The studies' in-process caches of compiled programs, keyed by content, and compile timing.

A sweep's chunk evaluator, the worst-case objective and robust tuning's inner search each compile
once per set-up and are reused while the set-up is unchanged; their keys hold the system's content
(:func:`~smcjax.systems.system_key`) and the engine (:func:`~smcjax.batch.engine.engine_key`),
never a bare name, so an edited study file gets a new program.
"""

from __future__ import annotations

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


def timed_compile(jitted, *args, log: Callable[[str], None] | None = None, what: str = "program"):
    """``jitted.lower(*args).compile()`` and its wall time in seconds; with ``log``, a line when the
    compile starts and one when it ends (compiles of the closed loop take seconds to minutes)."""
    if log is not None:
        log(f"compiling {what} ...")
    t = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    seconds = time.perf_counter() - t
    if log is not None:
        log(f"compiled {what} in {seconds:.1f} s")
    return compiled, seconds


__all__ = ["ProgramCache", "timed_compile"]
