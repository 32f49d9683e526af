"""Fault gates of the lockstep plant (`swarm-plant --lockstep --lockstep-gated`, swarm.net.gate).

`swarm run` arms one gate per fault instant of its scenario ([[faults]]: t0 + at_s on the step
grid). The loop (sitl_plant.lockstep) then
- does not make its first step before the gates are armed (sim time stands at the epoch, so no
  instant can pass before its gate exists);
- at a gate instant, once every member's setpoint for it is in (the agents have finished that
  tick), holds sim time and says so in every ClockSample (gate_ns) until `swarm run` releases
  it, having applied that instant's faults to the processes;
- on release, takes the vehicles of the stopped or killed agents out of the barrier at once
  (`leave`) and expects those of continued agents back from this instant (`join`: the barrier
  waits for their setpoint of the instant, as for any member, and their liveliness may be late
  to come back, so it is not held against them until they deliver); keeps the vehicles of
  isolated agents (`isolate`: cut off from Zenoh, still ticking) in the barrier although their
  liveliness is gone, until a release names them in `rejoin`.
The Zenoh callback (GateService's) only records requests under a lock; the loop applies them.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from swarm.messages import LockstepGate, LockstepGateReply

__all__ = ["FaultGates", "Release"]


@dataclass
class Release:
    gate_ns: int
    leave: list[int]
    join: list[int]
    mute: list[int]
    isolate: list[int] = field(default_factory=list)
    rejoin: list[int] = field(default_factory=list)


@dataclass
class FaultGates:
    gated: bool  # --lockstep-gated: nothing steps before arm
    armed: bool = False
    pending: list[int] = field(default_factory=list)  # gate instants not released yet, sorted
    held_ns: int | None = None  # the gate sim time stands at (published in ClockSample.gate_ns)
    releases: list[Release] = field(default_factory=list)
    joining: set[int] = field(default_factory=set)  # joined at a release, no setpoint yet
    isolated: set[int] = field(default_factory=set)  # members whose liveliness is gone by design
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.armed = not self.gated

    def handle(self, req: LockstepGate, now_ns: int) -> LockstepGateReply:
        """The queryable's handler (Zenoh's thread): record, never block."""
        with self._lock:
            if req.op == "arm":
                past = [t for t in req.at_ns if t < now_ns]
                if past:
                    return LockstepGateReply(
                        ok=False, sim_ns=now_ns,
                        reason=f"gate at sim {past[0]} ns is already past (sim time {now_ns} ns)",
                    )
                self.pending = sorted(set(self.pending) | set(req.at_ns))
                self.armed = True
                return LockstepGateReply(ok=True, sim_ns=now_ns)
            if req.gate_ns is None or req.gate_ns not in self.pending:
                if any(r.gate_ns == req.gate_ns for r in self.releases):
                    return LockstepGateReply(ok=True, sim_ns=now_ns)  # a retry
                return LockstepGateReply(ok=False, sim_ns=now_ns, reason=f"no gate at {req.gate_ns}")
            if not any(r.gate_ns == req.gate_ns for r in self.releases):
                self.releases.append(Release(
                    req.gate_ns, list(req.leave), list(req.join), list(req.mute), list(req.isolate), list(req.rejoin)
                ))
            return LockstepGateReply(ok=True, sim_ns=now_ns)

    def due(self, now_ns: int) -> int | None:
        """The gate instant sim time must stand at now (None: free to step)."""
        with self._lock:
            return self.pending[0] if self.pending and self.pending[0] <= now_ns else None

    def take_release(self, gate_ns: int) -> Release | None:
        """The release of that gate, if it came (the gate is then gone)."""
        with self._lock:
            for r in self.releases:
                if r.gate_ns == gate_ns:
                    self.pending.remove(gate_ns)
                    return r
            return None
