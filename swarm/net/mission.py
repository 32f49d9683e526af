"""The mission a running ground station flies, for `swarm-ground phase` (Zenoh patterns).

MissionService (in `swarm-ground run`): a queryable on swarm/<fleet>/ground/mission answering the
newest DesignRecord, its own or a newer one published on ground/design (by a phase upload), so
the next phase is designed on top of every phase already uploaded; on_newer lets the ground
station adopt it (its monitor re-publishes the design when a listener joins). query_mission asks for it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from swarm.errors import WireError
from swarm.messages import DesignRecord, decode, encode
from swarm.net import keys

__all__ = ["MissionService", "query_mission"]


class MissionService:
    """Serve the newest DesignRecord of `fleet` (a context manager; close() undeclares)."""

    def __init__(
        self, session: Any, fleet: str, record: DesignRecord,
        on_newer: Callable[[DesignRecord], None] | None = None,
    ) -> None:
        self.fleet = fleet
        self._on_newer = on_newer
        self._record = record
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.ground_design(fleet), self._on_design)
        self._queryable = session.declare_queryable(
            keys.ground_mission(fleet), self._on_query, complete=True
        )

    @property
    def record(self) -> DesignRecord:
        with self._lock:
            return self._record

    def _on_design(self, sample: zenoh.Sample) -> None:
        try:
            record = decode(sample.payload.to_bytes(), DesignRecord)
        except WireError:
            return
        with self._lock:
            # A phase upload appends to the mission's text (stamps may be wall or sim time).
            mine = self._record.scenario_toml
            newer = record.fleet == self.fleet and record.scenario_toml != mine and record.scenario_toml.startswith(mine)
            if newer:
                self._record = record
        if newer and self._on_newer is not None:
            self._on_newer(record)

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(keys.ground_mission(self.fleet), encode(self.record))

    def close(self) -> None:
        for entity in (self._queryable, self._sub):
            try:
                entity.undeclare()
            except Exception:  # the session may be closed already
                pass

    def __enter__(self) -> MissionService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def query_mission(session: Any, fleet: str, timeout_s: float = 2.0) -> DesignRecord | None:
    """The mission a ground station of `fleet` serves (None if none answers)."""
    replies = session.get(keys.ground_mission(fleet), timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            try:
                return decode(reply.ok.payload.to_bytes(), DesignRecord)
            except WireError:
                continue
    return None
