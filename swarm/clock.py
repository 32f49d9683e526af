"""Injected time: core logic takes time from a Clock, never from time.time() directly.

Time is int nanoseconds. WallClock is the real one (shared by all processes on a machine, and
with GPS time on real vehicles); ManualClock is for deterministic tests and replay.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["Clock", "WallClock", "ManualClock", "NS_PER_S"]

NS_PER_S = 1_000_000_000


class Clock(Protocol):
    def now_ns(self) -> int:
        """Wall-clock time in ns (comparable across processes; used for stamps)."""
        ...

    def sleep_until_ns(self, deadline_ns: int) -> None:
        """Block until now_ns() >= deadline_ns (returns at once if already past)."""
        ...


class WallClock:
    """System time; sleeps with a short spin at the end for a tight period."""

    def now_ns(self) -> int:
        return time.time_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        while True:
            remaining = deadline_ns - time.time_ns()
            if remaining <= 0:
                return
            time.sleep(min(remaining, 50_000_000) / NS_PER_S)


class ManualClock:
    """A clock that only moves when told; sleep_until advances it (single-threaded use)."""

    def __init__(self, start_ns: int = 0) -> None:
        self._now = start_ns
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._now

    def advance_ns(self, delta_ns: int) -> None:
        with self._lock:
            self._now += delta_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        with self._lock:
            self._now = max(self._now, deadline_ns)
