"""Injected time: core logic takes time from a Clock, never from time.time() directly.

Time is int nanoseconds. WallClock is the real one (shared by all processes on a machine, and
with GPS time on real vehicles); ManualClock is for deterministic tests and replay.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

__all__ = ["Clock", "WallClock", "ManualClock", "LockstepClock", "NS_PER_S", "SIM_EPOCH_NS", "sim_time_ns"]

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


# --- lockstep simulated time ----------------------------------------------------------------

# Simulated time starts here (2026-01-01T00:00:00Z): sim stamps look like wall stamps, so
# everything that compares or prints stamps keeps working. The lockstep plant owns sim time and
# reports it as time_boot_ms since this epoch (MAVLink) and on the fleet's clock key (Zenoh).
SIM_EPOCH_NS = 1_767_225_600 * NS_PER_S


def sim_time_ns(time_boot_ms: int) -> int:
    """The sim instant of a lockstep plant's time_boot_ms."""
    return SIM_EPOCH_NS + int(time_boot_ms) * 1_000_000


class LockstepClock:
    """Simulated time as its owner (the plant) last reported it.

    now_ns() is the latest reported instant (SIM_EPOCH_NS before any report); advance_to() is
    called by whatever hears the plant (telemetry, the clock key) and never moves time back;
    sleep_until_ns() blocks until the reported time reaches the deadline, or until the stop
    event is set (it then returns early: callers check their stop event).
    """

    def __init__(self, stop: threading.Event | None = None) -> None:
        self._now = SIM_EPOCH_NS
        self._cond = threading.Condition()
        self._stop = stop
        self.reports = 0

    def now_ns(self) -> int:
        return self._now

    def advance_to(self, t_ns: int) -> None:
        with self._cond:
            self.reports += 1
            if t_ns > self._now:
                self._now = t_ns
                self._cond.notify_all()

    def wake(self) -> None:
        """Wake every sleeper (after setting the stop event)."""
        with self._cond:
            self._cond.notify_all()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        stop = self._stop
        with self._cond:
            while self._now < deadline_ns:
                if stop is not None and stop.is_set():
                    return
                self._cond.wait(0.05)

    def wait_until_ns(self, deadline_ns: int, timeout_s: float) -> bool:
        """Like sleep_until_ns with a wall-clock timeout; True if sim time reached the deadline."""
        end = time.monotonic() + timeout_s
        stop = self._stop
        with self._cond:
            while self._now < deadline_ns:
                left = end - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return False
                self._cond.wait(min(left, 0.05))
            return True
