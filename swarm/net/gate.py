"""A lockstep plant's fault gates (Zenoh patterns): deterministic fault instants in sim time.

`swarm run --lockstep` with [[faults]] starts the plant with --lockstep-gated and arms one gate
per fault instant (t0 + at_s, on the step grid) once it knows t0. The plant (GateService, in
sitl_plant.lockstep) then holds sim time at each gate instant, after every member's setpoint for
it is in, and says so in its ClockSample (gate_ns); the launcher applies the faults of that
instant to the processes, and releases the gate with the barrier changes that follow from them
(a stopped or killed agent leaves at once, a continued one is expected back). So every agent
sees a fault at the same sim instant, whatever the machine's load.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import zenoh

from swarm.errors import TransportError, WireError
from swarm.messages import LockstepGate, LockstepGateReply, decode, encode
from swarm.net import keys

__all__ = ["GateService", "request_gate"]


class GateService:
    """The plant's side: a queryable on plant/gate; handler(request) -> reply (must be quick,
    it runs in Zenoh's thread)."""

    def __init__(
        self, session: Any, fleet: str, handler: Callable[[LockstepGate], LockstepGateReply], sim_ns: Callable[[], int]
    ) -> None:
        self.fleet = fleet
        self._handler = handler
        self._sim_ns = sim_ns
        self._queryable = session.declare_queryable(keys.plant_gate(fleet), self._on_query, complete=True)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            reply = self._handler(decode(payload, LockstepGate))
        except WireError as exc:
            reply = LockstepGateReply(ok=False, sim_ns=self._sim_ns(), reason=str(exc))
        except Exception as exc:  # a handler bug must still answer, with the reason
            reply = LockstepGateReply(ok=False, sim_ns=self._sim_ns(), reason=f"internal: {exc!r}")
        query.reply(keys.plant_gate(self.fleet), encode(reply))

    def close(self) -> None:
        try:
            self._queryable.undeclare()
        except Exception:  # the session may be closed already
            pass

    def __enter__(self) -> GateService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def request_gate(session: Any, fleet: str, request: LockstepGate, timeout_s: float = 5.0) -> LockstepGateReply:
    """Send one gate request to the fleet's lockstep plant; TransportError if none answers."""
    replies = session.get(keys.plant_gate(fleet), payload=encode(request), timeout=timeout_s)
    for reply in replies:
        if reply.ok is not None:
            try:
                return decode(reply.ok.payload.to_bytes(), LockstepGateReply)
            except WireError as exc:
                raise TransportError(f"plant gate: {exc}") from None
    raise TransportError(
        f"plant gate: no lockstep plant of fleet {fleet!r} answered on {keys.plant_gate(fleet)} within {timeout_s:g} s"
        " (is it running with --lockstep-gated?)"
    )
