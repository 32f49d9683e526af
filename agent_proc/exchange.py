"""What an agent tells its neighbours about itself, and what it reads of theirs.

Own state: published as soon as the vehicle reports it (where the link is read), so a
neighbour's copy is at most one telemetry period old and already carries the velocity of this
agent's latest command; a tick that finds no new state since the previous tick publishes the
latest one again, so there is at least one state per tick. Whether a state may go out at all
is the Agent's call (`may_publish`: only while it controls its vehicle).

Neighbour states: one RingChannel cache per neighbour the configuration names (LatestCache),
drained by the control tick, never blocking the session.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from typing import Any, Self

from swarm.mavlink.link import VehicleState
from swarm.messages import AgentState
from swarm.net import keys, transport

__all__ = ["StateExchange"]


class StateExchange:
    """The agent's state publisher and its neighbours' caches (a context manager: close()
    undeclares all of them)."""

    def __init__(
        self,
        session: Any,
        fleet: str,
        agent_id: int,
        counter: transport.DropCounter,
        *,
        may_publish: Callable[[], bool],
        faults: transport.FaultInjection | None = None,
        reliable: bool = False,
    ) -> None:
        """reliable: publish states reliably, blocking on congestion (lockstep: a dropped state
        would make a neighbour wait out its timeout and leave the sim timeline)."""
        self.session = session
        self.fleet = fleet
        self.me = agent_id
        self._counter = counter
        self._may_publish = may_publish
        self._faults = faults
        self._caches: dict[int, transport.LatestCache] = {}
        self._seq = 0
        self._lock = threading.Lock()
        self._own: AgentState | None = None
        self._fresh = False  # published since the last tick
        self._followed: set[int] = set()
        self._last_heard: dict[int, AgentState] = {}  # isolated: what was heard last
        publisher = transport.BlockingPublisher if reliable else transport.StatePublisher
        self._publisher_type = publisher
        self.publisher: Any = publisher(session, keys.agent_state(fleet, agent_id))

    # --- own state (where the link is read, and the tick) ------------------------------------

    def publish_own(self, vs: VehicleState) -> AgentState:
        """Stamp and number the vehicle's state; publish it if may_publish()."""
        local = list(vs.position_local_ned_m)
        if not all(math.isfinite(x) for x in local):
            local = []
        with self._lock:
            self._seq += 1
            own = AgentState(
                agent_id=self.me,
                seq=self._seq,
                stamp_ns=vs.stamp_ns,
                lat_deg=vs.lat_deg,
                lon_deg=vs.lon_deg,
                alt_m=vs.alt_m,
                velocity_ned_m_s=list(vs.velocity_ned_m_s),
                yaw_rad=vs.yaw_rad,
                position_local_ned_m=local,
            )
            if self._may_publish():
                self.publisher.put(own)
            self._own = own
            self._fresh = True
        return own

    def take_own(self, latest: Callable[[], VehicleState | None]) -> AgentState | None:
        """The own state for this tick: the one published since the previous tick, or (none
        was) the vehicle's latest state, published again."""
        with self._lock:
            own, fresh = self._own, self._fresh
            self._fresh = False
        if not fresh:
            vs = latest()
            if vs is not None:
                own = self.publish_own(vs)
                with self._lock:
                    self._fresh = False
        return own

    # --- neighbours -------------------------------------------------------------------------

    def follow(self, neighbours: Iterable[int]) -> None:
        """Listen to exactly these neighbours' states (a new configuration)."""
        wanted = self._followed = set(neighbours)
        if self.session is None:  # isolated: attach() listens to them
            return
        for nid in list(self._caches):
            if nid not in wanted:
                self._caches.pop(nid).close()
        for nid in wanted - set(self._caches):
            self._caches[nid] = transport.LatestCache(
                self.session, keys.agent_state(self.fleet, nid), AgentState, self._counter,
                faults=self._faults,
            )

    def neighbour_states(self) -> dict[int, AgentState]:
        """The latest state of each followed neighbour (isolated, or just back: the last one
        heard, which ages into stale as a silent neighbour's does)."""
        states = {nid: st for nid, st in self._last_heard.items() if nid in self._followed}
        for nid, cache in self._caches.items():
            latest = cache.poll().get(nid)
            if latest is not None:
                states[nid] = latest[0]
        return states

    @property
    def injected_drops(self) -> int:
        """Neighbour states discarded by --fault-drop (the experiment's own losses)."""
        return sum(cache.injected_drops for cache in self._caches.values())

    # --- isolation (agent_proc.isolation) ---------------------------------------------------

    def detach(self, offline: Any) -> list[Any]:
        """Publish nothing, hear nothing from now on (the publisher becomes `offline`); returns
        the endpoints to undeclare. neighbour_states() keeps the last states heard."""
        self._last_heard = self.neighbour_states()
        caches, self._caches = list(self._caches.values()), {}
        with self._lock:  # the MAVLink reader thread publishes under it
            old, self.publisher = self.publisher, offline
        self.session = None
        return [*caches, old]

    def attach(self, session: Any) -> None:
        """Publish and listen again, on a new session (after detach)."""
        self.session = session
        publisher = self._publisher_type(session, keys.agent_state(self.fleet, self.me))
        with self._lock:
            self.publisher = publisher
        self.follow(self._followed)

    # --- lifecycle --------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare the caches, then the publisher (each is tried; the first failure raises)."""
        caches, self._caches = list(self._caches.values()), {}
        failed: Exception | None = None
        for closable in [*caches, self.publisher]:
            try:
                closable.close()
            except Exception as exc:
                failed = failed or exc
        if failed is not None:
            raise failed

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
