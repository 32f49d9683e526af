"""Lockstep simulated time for the plant (`swarm-plant --lockstep`): the barrier and its loop.

The plant owns simulated time (int ns from swarm.clock.SIM_EPOCH_NS; its time_boot_ms counts
from that epoch). Time stands at the epoch until every expected vehicle has joined, i.e. sent a
SET_POSITION_TARGET_LOCAL_NED whose time_boot_ms is the current sim instant. It then advances
one lockstep period (physics substeps inside) only when every vehicle in the barrier has sent
its setpoint for the current instant; after each step every vehicle's telemetry goes out stamped
with the new instant, the truth is published, and so is a messages.ClockSample on
keys.sim_clock(fleet) for processes without MAVLink.

A setpoint whose type_mask ignores everything (TICK_MASK) only says "done with this tick": it
counts for the barrier and is not applied (an agent that does not fly still ticks).

Membership:
- joining: before the first step every vehicle is expected; once one has joined the others have
  `timeout_s` (wall clock) to join, else they are dropped (named) and time goes on;
- leaving: a vehicle whose agent's liveliness token (swarm/<fleet>/alive/agent/<id>) is gone
  leaves at once; its vehicle then fails safe in sim time, as in real time (not one of an
  isolated agent, named at a fault gate: it still ticks, cut off from Zenoh only);
- dropped: a vehicle whose setpoint for the current instant does not come within `timeout_s` of
  wall-clock time is dropped, reported by name (log and status line), and time goes on;
- rejoining: a vehicle that is not a member rejoins when its setpoint for the current instant
  comes.
With no member left sim time goes on at the pace (`speed`, or 1 for max) so failsafes still run.

Fault gates (`--lockstep-gated`, sitl_plant.gates): sim time stands at each instant `swarm run`
armed on plant/gate until it releases it, with the barrier changes its faults make.

While frozen the plant still answers commands, sends heartbeats (on wall time, stamped with sim
time) and repeats the current telemetry (the same time_boot_ms) every REPEAT_S, so a bridge can
connect and a lost datagram cannot hang a vehicle.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

from sitl_plant.gates import FaultGates
from swarm.clock import NS_PER_S, SIM_EPOCH_NS
from swarm.errors import VehicleError
from swarm.mavlink.conventions import LOCKSTEP_TICK_MASK

__all__ = ["TICK_MASK", "Barrier", "LockstepLoop", "REPEAT_S"]

_log = logging.getLogger("sitl_plant")

TICK_MASK = LOCKSTEP_TICK_MASK  # every field ignored: a bare tick
REPEAT_S = 0.1  # wall seconds without a step before the current telemetry is sent again


@dataclass
class Barrier:
    """Who must deliver the current tick before sim time advances (vehicle ids 1..n)."""

    n: int
    timeout_s: float
    members: set[int] = field(default_factory=set)
    delivered: dict[int, int] = field(default_factory=dict)  # id -> latest time_boot_ms seen
    dropped: set[int] = field(default_factory=set)  # by the wall timeout, not back yet
    left: set[int] = field(default_factory=set)  # liveliness gone, not back yet
    started: bool = False
    first_join_wall: float | None = None
    tick_wall: float = 0.0
    drops: int = 0
    rejoins: int = 0
    events: list[str] = field(default_factory=list)

    def deliver(self, vid: int, time_boot_ms: int, current_ms: int, wall: float) -> None:
        if time_boot_ms > self.delivered.get(vid, -1):
            self.delivered[vid] = time_boot_ms
        if time_boot_ms != current_ms or vid in self.members:
            return
        if not self.started:
            self.members.add(vid)
            if self.first_join_wall is None:
                self.first_join_wall = wall
            if len(self.members) == self.n:
                self._start(wall, "every vehicle joined")
            return
        self.members.add(vid)
        self.dropped.discard(vid)
        self.left.discard(vid)
        self.rejoins += 1
        self.events.append(f"vehicle {vid} rejoined the lockstep barrier")

    def _start(self, wall: float, why: str) -> None:
        self.started = True
        self.tick_wall = wall
        self.events.append(f"lockstep: sim time starts ({why}; members {sorted(self.members)})")

    def leave(self, vid: int) -> None:
        if vid in self.members:
            self.members.discard(vid)
            self.left.add(vid)
            self.events.append(f"vehicle {vid} left the lockstep barrier: agent {vid} is gone (liveliness)")

    def check_timeouts(self, current_ms: int, wall: float) -> None:
        if not self.started:
            if self.first_join_wall is not None and wall - self.first_join_wall > self.timeout_s:
                missing = sorted(set(range(1, self.n + 1)) - self.members)
                self.dropped.update(missing)
                self.drops += len(missing)
                self._start(wall, f"vehicles {missing} did not join within {self.timeout_s:g} s: dropped")
            return
        if wall - self.tick_wall <= self.timeout_s:
            return
        late = sorted(v for v in self.members if self.delivered.get(v, -1) < current_ms)
        for vid in late:
            self.members.discard(vid)
            self.dropped.add(vid)
            self.drops += 1
            self.events.append(
                f"vehicle {vid} dropped from the lockstep barrier: no setpoint for sim t ="
                f" {current_ms / 1000:.3f} s within {self.timeout_s:g} s (wall clock)"
            )

    def ready(self, current_ms: int) -> bool:
        return self.started and all(self.delivered.get(v, -1) >= current_ms for v in self.members)

    def stepped(self, wall: float) -> None:
        self.tick_wall = wall


class LockstepLoop:
    """The plant's loop in lockstep (Plant.run calls run() when options.lockstep is set)."""

    def __init__(self, plant: Any) -> None:
        cfg = plant.cfg
        self.plant = plant
        self.period_ns = int(cfg.lockstep_period_ms) * 1_000_000
        if self.period_ns <= 0:
            raise VehicleError(f"--lockstep-period-ms {cfg.lockstep_period_ms}: must be > 0")
        if self.period_ns % plant._step_ns:
            # Physics substeps must tile the period: the first whole division of it at or
            # below the --rate-hz step (e.g. 50 ms at 250 Hz: 16 substeps of 3.125 ms).
            k = -(-self.period_ns // plant._step_ns)
            while self.period_ns % k:
                k += 1
            plant._step_ns = self.period_ns // k
        self.speed: float | None = cfg.speed
        self.barrier = Barrier(plant.n, cfg.lockstep_timeout_s)
        self.step = 0
        self.wall_start: float | None = None
        self.sim_start_ns = plant.clock.now_ns()
        self._clock_pub: Any = None
        self._alive: Any = None
        self._seen_alive: set[int] = set()
        self.gates = FaultGates(bool(getattr(cfg, "lockstep_gated", False)))
        # Vehicles of agents a fault gate took out (stopped, killed): no step telemetry until
        # released back, so a continued agent does not wake to a backlog of instants it missed
        # but to the current one (sent when the gate that expects it back is released).
        plant.muted_vehicles = set()
        self._gate_service: Any = None

    # --- what dispatch calls -------------------------------------------------------------
    def current_ms(self) -> int:
        return (self.plant.clock.now_ns() - SIM_EPOCH_NS) // 1_000_000

    def on_setpoint(self, i: int, time_boot_ms: int) -> None:
        self.barrier.deliver(i + 1, int(time_boot_ms), self.current_ms(), time.monotonic())

    # --- status ----------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        b = self.barrier
        now = self.plant.clock.now_ns()
        sim_s = (now - self.sim_start_ns) / NS_PER_S
        wall_s = time.monotonic() - self.wall_start if self.wall_start is not None else 0.0
        return {
            "sim_ns": now,
            "sim_s": round(sim_s, 3),
            "step": self.step,
            "period_ms": self.period_ns // 1_000_000,
            "speed": self.speed,
            "started": b.started,
            "members": sorted(b.members),
            "dropped": sorted(b.dropped),
            "left": sorted(b.left),
            "drops": b.drops,
            "rejoins": b.rejoins,
            "real_time_factor": round(sim_s / wall_s, 3) if wall_s > 0 else None,
            **({"gates_pending": len(self.gates.pending), "gate_ns": self.gates.held_ns} if self.gates.gated else {}),
        }

    # --- the loop --------------------------------------------------------------------------
    def _open(self) -> None:
        plant = self.plant
        if plant._session is None:
            return
        from swarm.net import keys, transport

        # Lockstep records must be complete: truth and clock go reliably (blocking on
        # congestion only delays sim time), not best effort as in real time.
        self._clock_pub = transport.BlockingPublisher(plant._session, keys.sim_clock(plant.cfg.fleet))
        if plant._truth_pub is not None:
            plant._truth_pub.close()
            plant._truth_pub = transport.BlockingPublisher(plant._session, keys.plant_truth(plant.cfg.fleet))
        self._alive = transport.LivelinessWatcher(plant._session, plant.cfg.fleet, "agent")
        from swarm.net.gate import GateService

        clock = plant.clock
        self._gate_service = GateService(
            plant._session, plant.cfg.fleet, lambda req: self.gates.handle(req, clock.now_ns()), clock.now_ns
        )

    def _close(self) -> None:
        for obj in (self._gate_service, self._alive, self._clock_pub):
            if obj is None:
                continue
            try:
                obj.close()
            except Exception as exc:
                _log.debug("closing %r: %r", obj, exc)
        self._alive = self._clock_pub = self._gate_service = None

    def _publish(self, now: int) -> None:
        plant = self.plant
        plant._send_telemetry(now)
        plant._publish_truth(now)
        if self._clock_pub is not None:
            from swarm.messages import ClockSample

            b = self.barrier
            try:
                self._clock_pub.put(
                    ClockSample(
                        stamp_ns=now,
                        step=self.step,
                        period_ns=self.period_ns,
                        speed=self.speed,
                        members=sorted(b.members),
                        dropped=sorted(b.dropped),
                        gate_ns=self.gates.held_ns,
                    )
                )
            except Exception as exc:
                plant.counters.bump("clock_put_errors")
                _log.debug("clock put: %r", exc)

    def _liveliness(self) -> None:
        if self._alive is None:
            return
        alive = set()
        for ident in self._alive.alive():
            try:
                alive.add(int(ident))
            except ValueError:
                continue
        self._seen_alive |= alive
        if self.gates.held_ns is not None:
            return  # at a fault gate the release says who leaves (an isolated agent still ticks)
        for vid in sorted(self.barrier.members):
            gates = self.gates
            if vid in self._seen_alive and vid not in alive and vid not in gates.joining | gates.isolated:
                self.barrier.leave(vid)

    def _at_gate(self, wall: float) -> bool:
        """True while sim time must stand at a fault gate (sitl_plant.gates)."""
        gates, b = self.gates, self.barrier
        if not gates.armed:
            return True
        now = self.plant.clock.now_ns()
        current = self.current_ms()
        if gates.joining:
            gates.joining = {v for v in gates.joining if self.barrier.delivered.get(v, -1) < current}
        gate = gates.due(now)
        if gate is None:
            return False
        if b.members and not b.ready(current):
            return True  # the agents finish this instant's tick first
        if gates.held_ns != gate:
            gates.held_ns = gate
            b.events.append(f"lockstep: sim time held at the fault gate t = {current / 1000:.3f} s")
            self._publish(now)
        release = gates.take_release(gate)
        if release is None:
            return True
        self.plant.muted_vehicles.update(vid - 1 for vid in release.mute)
        for vid in release.leave:
            if vid in b.members:
                b.members.discard(vid)
                b.left.add(vid)
            b.events.append(f"vehicle {vid} left the lockstep barrier at the fault gate t = {current / 1000:.3f} s")
        for vid in release.join:
            self.plant.muted_vehicles.discard(vid - 1)
            b.members.add(vid)
            b.dropped.discard(vid)
            b.left.discard(vid)
            if b.delivered.get(vid, -1) < current:
                gates.joining.add(vid)
            b.events.append(f"vehicle {vid} expected back in the lockstep barrier at t = {current / 1000:.3f} s")
        for vid in release.isolate:
            gates.isolated.add(vid)
            b.members.add(vid)  # its token went while sim time stood at the gate
            b.left.discard(vid)
            b.events.append(f"vehicle {vid} stays in the lockstep barrier: agent {vid} is isolated (no Zenoh)")
        for vid in release.rejoin:
            gates.isolated.discard(vid)
        gates.held_ns = None
        b.tick_wall = wall  # the wall timeout of the joined starts now, not at the last step
        if release.join:
            self._publish(now)  # the joined get the current instant's telemetry at once
        return True  # the next pass steps once every member (the joined too) is in

    def _may_step(self, wall: float) -> bool:
        b = self.barrier
        if not b.started or self._at_gate(wall):
            return False
        if b.members:
            if not b.ready(self.current_ms()):
                return False
            speed = self.speed
        else:
            speed = self.speed or 1.0  # nobody to wait for: failsafes run at a visible pace
        if speed is None or self.wall_start is None:
            return True
        due = self.wall_start + (self.step + 1) * self.period_ns / NS_PER_S / speed
        return wall >= due

    def _advance(self, wall: float) -> None:
        plant = self.plant
        if self.wall_start is None:
            self.wall_start = wall
        plant.clock.advance_ns(self.period_ns)
        now = plant.clock.now_ns()
        plant._advance_to(now)
        self.step += 1
        self._publish(now)
        plant._poll_commands()
        self.barrier.stepped(wall)

    def run(self, duration_s: float | None = None) -> None:
        plant = self.plant
        if plant._sel is None:
            raise VehicleError("Plant.run() before open()")
        self._open()
        try:
            self._loop(duration_s)
        finally:
            self._close()

    def _loop(self, duration_s: float | None) -> None:
        plant = self.plant
        clock = plant.clock
        fleet = plant.fleet
        select = plant._sel.select
        status_s = plant.cfg.status_interval_s
        wall0 = time.monotonic()
        end = wall0 + duration_s if duration_s is not None else None
        plant._started_ns = clock.now_ns()
        plant._next_step = clock.now_ns() + plant._step_ns
        next_status = wall0 + status_s if status_s > 0 else None
        next_slow = wall0
        last_out = wall0
        self._publish(clock.now_ns())
        b = self.barrier
        while not plant._stop:
            wall = time.monotonic()
            if end is not None and wall >= end:
                break
            self._liveliness()
            b.check_timeouts(self.current_ms(), wall)
            stepped = False
            if self._may_step(wall):
                self._advance(wall)
                last_out = wall
                stepped = True
            elif wall - last_out >= REPEAT_S:
                self._publish(clock.now_ns())
                plant._poll_commands()
                last_out = wall
            if wall >= next_slow:
                plant._send_slow(clock.now_ns())
                next_slow = wall + 1.0
            if b.events:
                for text in b.events:
                    (_log.warning if ("dropped" in text or "left" in text) else _log.info)("%s", text)
                b.events.clear()
                plant.request_status()
            if fleet.events:
                for text in fleet.events:
                    _log.info("%s", text)
                fleet.events.clear()
            if plant._status_requested or (next_status is not None and wall >= next_status):
                plant._status_requested = False
                plant.log_status()
                if next_status is not None:
                    next_status = wall + status_s
            if stepped:
                timeout = 0.0  # read what the step's telemetry brings back at once
            else:
                timeout = min(0.01, max(0.0, last_out + REPEAT_S - wall))
                if b.started and self.speed is not None and self.wall_start is not None:
                    due = self.wall_start + (self.step + 1) * self.period_ns / NS_PER_S / self.speed
                    timeout = min(timeout, max(0.0, due - wall))
            for key, _mask in select(timeout):
                plant._receive(key.data)
