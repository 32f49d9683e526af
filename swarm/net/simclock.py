"""A lockstep plant's simulated time for processes without MAVLink (ground station, recorder).

    with SimClockFollower(session, fleet) as follower:
        follower.wait_first(5.0)          # False: no lockstep plant on this fleet
        t = follower.clock.now_ns()       # swarm.clock.LockstepClock

The plant publishes a messages.ClockSample on keys.sim_clock(fleet) after every step (and every
~0.1 s while sim time stands); the follower moves a LockstepClock to its stamp.
"""

from __future__ import annotations

import threading
from typing import Any

from swarm.clock import LockstepClock
from swarm.errors import WireError
from swarm.messages import ClockSample, decode
from swarm.net import keys

__all__ = ["SimClockFollower"]


class SimClockFollower:
    def __init__(self, session: Any, fleet: str, stop: threading.Event | None = None) -> None:
        self.clock = LockstepClock(stop)
        self.latest: ClockSample | None = None
        self.bad = 0
        self._first = threading.Event()
        self._sub = session.declare_subscriber(keys.sim_clock(fleet), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), ClockSample)
        except (WireError, AttributeError, TypeError):
            self.bad += 1
            return
        self.latest = msg
        self.clock.advance_to(msg.stamp_ns)
        self._first.set()

    def wait_first(self, timeout_s: float) -> bool:
        """Block until the first clock sample (True) or timeout_s of wall time (False)."""
        return self._first.wait(timeout_s)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # a closing session: nothing left to release
            pass

    def __enter__(self) -> SimClockFollower:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
