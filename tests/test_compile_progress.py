"""The compile announcements (issue 20): a line at the start, a heartbeat on long compiles, a line at the end."""

from __future__ import annotations

import threading
import time

from smcjax.studies.cache import announced_compile


def test_a_long_compile_is_announced_with_a_heartbeat():
    lines: list[str] = []
    with announced_compile(lines.append, "the test program", every=0.05) as timing:
        time.sleep(0.3)
    assert lines[0] == "compiling the test program ..."
    beats = [s for s in lines if s.startswith("  still compiling the test program: ")]
    assert len(beats) >= 2, lines
    assert lines[-1].startswith("compiled the test program in ")
    assert timing["seconds"] >= 0.3
    n = len(lines)
    time.sleep(0.15)  # the heartbeat stops with the compile
    assert len(lines) == n
    assert not any(t.name == "smcjax-compile-heartbeat" and t.is_alive() for t in threading.enumerate())


def test_no_log_means_no_output_and_no_thread():
    before = threading.active_count()
    with announced_compile(None, "quiet", every=0.01) as timing:
        time.sleep(0.05)
    assert timing["seconds"] > 0
    assert threading.active_count() == before


def test_a_failed_compile_stops_the_heartbeat():
    lines: list[str] = []
    try:
        with announced_compile(lines.append, "a bad program", every=0.02):
            raise RuntimeError("XLA failed")
    except RuntimeError:
        pass
    time.sleep(0.1)
    assert not any(s.startswith("  still compiling") for s in lines)
    assert not any(s.startswith("compiled a bad program") for s in lines)
