"""One agent: its vehicle link, its Zenoh endpoints and the control loop.

Threads: the main thread runs the loop (one tick per control period on the injected clock) and,
between ticks, reads the MAVLink link (a link opened with reader_thread=False: the real-time
process; in lockstep a reader thread keeps the latest vehicle state, the loop waits on sim time);
Zenoh callbacks only queue (commands), store (a
validated configuration) or count (liveliness). Nothing a tick needs can block on the network
except the short vehicle commands (arm, mode), which happen outside the running control loop.

Own state: published as soon as the vehicle reports it, and at least once per tick
(agent_proc.exchange, which also holds the neighbours' caches). The state is what neighbours fly
the formation law on, so it is published only while this agent controls its vehicle: never in
"error", nor while it recovers from one, nor while "running" with a vehicle that does not say
OFFBOARD (or whose heartbeat is lost). Its neighbours then find its last state stale
(neighbour_timeout_s) and hold, instead of flying on a vehicle nobody steers.

Recovery: a vehicle failure during a mission (it left OFFBOARD, e.g. a failsafe to HOLD after
a stall of this process; or its heartbeat stopped) puts the agent in "error" and it remembers
the mission t0. Once the vehicle's heartbeat is fresh again it re-runs takeoff -> start(t0)
itself (at most once per RECOVER_PERIOD_S) and is back in "running" with the same t0; a stop
or land command ends that.

The fleet commands are carried out in agent_proc.fleet_commands, the lockstep loop is in
agent_proc.lockstep_loop (both mixins of Agent, on its state).

Per tick, in this order (the command goes out as early as possible):
    latest own state -> [flying] compute + send the setpoint -> [running] publish ControlReport
    -> apply a new configuration -> handle fleet commands -> [error] recover
    -> status (on transitions and at 2 Hz)
"""

from __future__ import annotations

import contextlib
import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

from agent_proc.exchange import StateExchange
from agent_proc.fleet_commands import FleetCommands
from agent_proc.isolation import Isolation, IsolationSwitch, SessionSlot
from agent_proc.lifecycle import OFFBOARD_PHASES, Phase
from agent_proc.lockstep_loop import LockstepLoop
from agent_proc.pause_sync import PauseSync
from swarm.clock import NS_PER_S, Clock, WallClock
from swarm.errors import SwarmError, VehicleError, WireError
from swarm.formation import control, phase_law
from swarm.mavlink.link import VehicleLink, VehicleState
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    ConfigAck,
    ControlReport,
    FleetCommand,
    LoopTiming,
    decode,
)
from swarm.net import keys, transport

__all__ = ["AgentOptions", "Agent", "OnExit"]

_log = logging.getLogger("agent")

OnExit = Literal["hold", "land", "none"]

OFFBOARD_STREAM_S = 1.0  # PX4 wants setpoints streaming before the switch to OFFBOARD
READY_ALTITUDE_TOL_M = 0.25
READY_CLIMB_TOL_M_S = 0.4
MODE_GRACE_S = 2.5  # heartbeats come at 1 Hz: the mode we asked for may show up that late
LINK_LOST_S = 3.0
STATUS_PERIOD_S = 0.5
RECOVER_PERIOD_S = 3.0  # at most one automatic takeoff -> start(t0) attempt per period
HEARTBEAT_FRESH_S = 1.5  # heartbeats come at 1 Hz: younger than this = the link is back


@dataclass(frozen=True)
class AgentOptions:
    """Everything an agent process needs (built from the command line by __main__; the
    process body is agent_proc.process.run)."""

    fleet: str
    agent_id: int
    mavlink: str
    mavlink_out: tuple[str, int] | None = None
    mavlink_key: bytes | None = field(default=None, repr=False)
    vehicle_sysid: int | None = None
    autopilot: str = "auto"  # px4 | ardupilot | auto (from the vehicle's HEARTBEAT)
    zenoh: transport.ZenohOptions = field(default_factory=transport.ZenohOptions)
    on_exit: OnExit = "hold"
    vehicle_timeout_s: float = 60.0
    default_rate_hz: float = 50.0
    faults: transport.FaultInjection | None = None  # experiments: drop/delay neighbour states
    # Lockstep simulated time (the plant's): see Agent.run_lockstep.
    lockstep: bool = False
    lockstep_timeout_s: float = 5.0  # wall seconds to wait for a neighbour's state of this tick


class Agent(FleetCommands, LockstepLoop, PauseSync, Isolation):
    """The lifecycle and the loop. Construct with an open session and an open vehicle link.

    Use as a context manager (or call shutdown()): leaving it leaves the vehicle as on_exit
    says and releases the agent's Zenoh endpoints.
    """

    def __init__(
        self,
        opts: AgentOptions,
        session: Any,
        link: VehicleLink,
        *,
        clock: Clock | None = None,
        stop: threading.Event | None = None,
        sessions: SessionSlot | None = None,
        isolation: IsolationSwitch | None = None,
    ) -> None:
        """sessions (the slot `session` came from) and isolation: what makes the isolate and
        rejoin faults possible (agent_proc.isolation); without them the agent never isolates."""
        self.opts = opts
        self.me = opts.agent_id
        self.fleet = opts.fleet
        self.session = session
        self.link = link
        self.clock = clock or WallClock()
        self.stop = stop or threading.Event()
        self.counter = transport.DropCounter()
        self.phase: Phase = "waiting_config"
        self.config: AgentConfig | None = None
        self.t0_ns: int | None = None
        self.pending_t0_ns: int | None = None
        self.commanded_hold = False
        self.last_error = ""
        self._config_lock = threading.Lock()
        self._pending_config: AgentConfig | None = None
        self._report_seq = 0
        self._phase_since_ns = 0
        self._offboard_since_ns: int | None = None
        self._last_status_ns = 0
        self._reported_state = ""
        self._last_out: control.ControlOutput | None = None
        self._rate_ticks = (0, 0)
        self._deadline_misses = 0
        self._ticks = 0
        self._setpoints_at_tick = 0
        self._last_data_age_s = 0.0
        self._stale: list[int] = []
        self._climb_by_command = False  # ArduPilot: NAV_TAKEOFF climbs, no setpoints until ready
        self._prev_control_ns: int | None = None
        self._recover_t0_ns: int | None = None  # the mission t0 to go back to after a failure
        self._recover_tried_ns: int | None = None
        self._engaged = False  # lockstep: holds a configuration and the mission schedule
        self._late_neighbours: set[int] = set()  # lockstep: waited out once, not waited for again
        self._scheduled: list[FleetCommand] = []  # commands with a later at_ns (lockstep schedule)

        self._slot = sessions
        self._isolation = isolation if sessions is not None else None
        # The own state's publisher and the neighbours' caches live as long as the agent (an
        # isolation detaches them, a rejoin attaches them to the new session); every other
        # endpoint is declared by _declare_endpoints, again after a rejoin.
        self.states = StateExchange(
            session, self.fleet, self.me, self.counter, may_publish=self.controls_vehicle,
            faults=opts.faults, reliable=opts.lockstep,
        )
        self._init_pause()
        try:
            self._endpoints = self._declare_endpoints(session)
        except BaseException:
            self.states.close()
            raise
        link.on_state = self._on_vehicle_state

    def _declare_endpoints(self, session: Any) -> contextlib.ExitStack:
        """Declare every endpoint but the state exchange's on `session`; returns what releases
        them (in reverse order). At construction and again after a rejoin (agent_proc.isolation)."""
        opts, f, me = self.opts, self.fleet, self.me
        with contextlib.ExitStack() as endpoints:
            keep = endpoints.enter_context
            # Lockstep: nothing may be dropped (the record of a deterministic run is complete).
            control_pub = transport.BlockingPublisher if opts.lockstep else transport.StatePublisher
            self.control_pub = keep(control_pub(session, keys.agent_control(f, me)))
            reliable = transport.BlockingPublisher if opts.lockstep else transport.ReliablePublisher
            self.status_pub = keep(reliable(session, keys.agent_status(f, me)))
            self.config_pub = keep(reliable(session, keys.agent_config_active(f, me)))
            self.commands = keep(transport.CommandListener(session, f, me, self.counter))
            self.liveliness = keep(transport.LivelinessWatcher(session, f, "agent"))
            self.token = keep(transport.declare_alive(session, f, "agent", me))
            self.queryable = keep(transport.serve_config(session, f, me, self._on_config))
            self._open_pause(session, keep)  # the fleet-wide pause (agent_proc.pause_sync)
            # Constructed: keep them open past this block (a failure above releases them).
            return endpoints.pop_all()

    @property
    def state_pub(self) -> Any:
        return self.states.publisher

    def __enter__(self) -> Agent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    # --- configuration (called in a Zenoh callback: validate, store, answer; never block) -----

    def _on_config(self, payload: bytes) -> ConfigAck:
        try:
            cfg = decode(payload, AgentConfig)
        except WireError as exc:
            self.counter.count("AgentConfig", str(exc))
            return ConfigAck(agent_id=self.me, config_id=None, ok=False, reason=str(exc))
        reason = control.check_config(cfg, fleet=self.fleet, agent_id=self.me) or self._update_problem(cfg)
        if reason:
            _log.warning("refused configuration %s: %s", cfg.config_id, reason)
            return ConfigAck(agent_id=self.me, config_id=cfg.config_id, ok=False, reason=reason)
        with self._config_lock:
            self._pending_config = cfg
        return ConfigAck(agent_id=self.me, config_id=cfg.config_id, ok=True)

    def _update_problem(self, cfg: AgentConfig) -> str:
        """In a mission only phases that switch more than two control periods from now may
        change (phase_law.update_problem): a late phase would switch this agent alone."""
        t0 = self.t0_ns if self.t0_ns is not None else self.pending_t0_ns
        with self._config_lock:
            current = self._pending_config or self.config
        mission_s = (self.clock.now_ns() - t0) / NS_PER_S if t0 is not None else None
        return phase_law.update_problem(current, cfg, mission_s, 2.0 / cfg.rate_hz)

    def _apply_pending_config(self) -> None:
        with self._config_lock:
            cfg, self._pending_config = self._pending_config, None
        if cfg is None:
            return
        self.config = cfg
        self.states.follow(phase_law.all_neighbours(cfg))
        if not self.opts.lockstep:  # a lockstep plant sends every step's telemetry by design
            self._stream_for_control(cfg.rate_hz)
        self.config_pub.put(cfg)
        _log.info(
            "configuration %s accepted: %dD, edges %s, rate %g Hz",
            cfg.config_id, cfg.dims, [e.edge for e in cfg.edges], cfg.rate_hz,
        )
        if self.phase == "waiting_config":
            self._set_phase("configured")

    def _stream_for_control(self, rate_hz: float) -> None:
        """The vehicle's telemetry at the control rate (each state is published to the fleet:
        more would cost every agent, the router and the recorder without reaching the law)."""
        try:
            self.link.stream_for_control(rate_hz)
        except VehicleError as exc:
            _log.warning("could not set the telemetry rate to %g Hz: %s", rate_hz, exc)

    # --- state ---------------------------------------------------------------------------------

    def _set_phase(self, phase: Phase, error: str = "") -> None:
        if error:
            self.last_error = error
            _log.error("%s", error)
        if phase != self.phase:
            _log.info("%s -> %s", self.phase, phase)
            self.phase = phase
            self._phase_since_ns = self.clock.now_ns()
            self._publish_status()  # every transition, at once

    def reported_state(self) -> Phase:
        if self.phase == "running":
            out = self._last_out
            if self.commanded_hold or (out is not None and out.holding):
                return "holding"
        return self.phase

    def controls_vehicle(self) -> bool:
        """May neighbours use this agent's state? Not in error, not while recovering from
        one, and while running only with a vehicle that says OFFBOARD and whose heartbeat is
        not lost (read where the link is read too, the reader thread in lockstep: plain attribute
        reads)."""
        phase = self.phase
        if phase == "error" or self._recover_t0_ns is not None:
            return False
        if phase != "running":
            return True
        return self.link.in_offboard and self.link.heartbeat_age_s() <= LINK_LOST_S

    def _on_vehicle_state(self, vs: VehicleState) -> None:
        if not self.stop.is_set():
            self.states.publish_own(vs)
        advance = getattr(self.clock, "advance_to", None)
        if advance is not None and self.opts.lockstep:
            advance(vs.stamp_ns)  # lockstep: the telemetry's sim time is this agent's time

    # --- the loop ------------------------------------------------------------------------------

    def period_ns(self) -> int:
        rate = self.config.rate_hz if self.config is not None else self.opts.default_rate_hz
        return max(int(round(NS_PER_S / rate)), 1)

    def run(self) -> int:
        """Tick until stop is set; returns the exit code (0 on a requested stop)."""
        if self.opts.lockstep:
            return self.run_lockstep()
        self._publish_status(force=True)
        next_ns = self.clock.now_ns()
        while not self.stop.is_set():
            self.link.read_until_ns(next_ns, self.clock)  # the vehicle's datagrams meanwhile
            period = self.period_ns()
            started = self.clock.now_ns()
            missed = started - next_ns > period // 2
            self.tick(missed)
            next_ns += period
            epoch = self.pending_t0_ns if self.pending_t0_ns is not None else self.t0_ns
            if epoch is not None:
                # Tick on the mission's grid t0 + k * period: every agent starts at t0 exactly
                # (not up to a period late, depending on when its process started) and samples
                # at the same instants as the others.
                k = -((epoch - next_ns) // period)  # ceil((next - epoch) / period)
                next_ns = epoch + k * period
            now = self.clock.now_ns()
            if now > next_ns:  # overran: skip the deadlines already past rather than burst
                skipped = (now - next_ns) // period + 1
                self._deadline_misses += int(skipped)
                next_ns += skipped * period
        return 0

    def tick(self, deadline_missed: bool = False) -> None:
        # The tick's instant, read once: in lockstep the plant steps as soon as every setpoint
        # of this instant is in, so the clock may already read the next instant once _fly has
        # sent ours. Scheduled commands fall due by the tick's instant, not by that.
        self._isolation_step()  # the launcher's isolate / rejoin (agent_proc.isolation)
        tick_ns = self.clock.now_ns()
        self._ticks += 1
        if self.opts.lockstep:
            self._setpoints_at_tick = self.link.setpoints_sent
        if deadline_missed:
            self._deadline_misses += 1
        own = self.states.take_own(self.link.state)
        try:
            self._fly(own, deadline_missed)
        except VehicleError as exc:
            self._vehicle_failed(str(exc))
        self._apply_pending_config()
        for cmd in self.commands.drain():
            if cmd.at_ns is not None and cmd.at_ns > tick_ns:
                self._schedule(cmd)
            else:
                self._on_command(cmd)
        if self._scheduled:
            due = [c for c in self._scheduled if c.at_ns is not None and c.at_ns <= tick_ns]
            if due:
                self._scheduled = [c for c in self._scheduled if c not in due]
                for cmd in due:
                    self._on_command(cmd, ack=False)
        if self.phase == "error":
            self._maybe_recover()
        if self.phase == "landing" and not self.link.armed:
            self._set_phase("landed")
        self._publish_status()

    def _fly(self, own: AgentState | None, deadline_missed: bool) -> None:
        phase = self.phase
        if phase not in OFFBOARD_PHASES:
            return
        cfg = self.config
        assert cfg is not None
        now = self.clock.now_ns()
        if phase != "arming":
            self._check_offboard(now)
        if own is None:
            self.link.send_velocity_body((0.0, 0.0, 0.0))
            return
        if self.opts.lockstep and phase != "running":
            # From the take-off on, not only in the law's ticks: the first control tick after t0
            # must find every publishing neighbour's previous state here, or it would count that
            # neighbour as not publishing and compute with an older state (seen in CI: one tick).
            self._await_neighbours(cfg, now)
        if phase == "arming":
            self.link.send_velocity_body((0.0, 0.0, 0.0))
            if now - self._phase_since_ns >= OFFBOARD_STREAM_S * NS_PER_S:
                self.link.set_mode_offboard(retries=2)
                self._offboard_since_ns = self.clock.now_ns()
                self._set_phase("taking_off")
            return
        if phase == "taking_off" and self._climb_by_command:
            # ArduCopter climbs on its NAV_TAKEOFF: a velocity setpoint now would end the climb.
            if self._at_altitude(cfg, own):
                self._climb_by_command = False
                self._set_phase("ready")
            return
        if phase in ("taking_off", "ready"):
            self.link.send_velocity_body(control.takeoff_command(cfg, own, now))
            if phase == "taking_off" and self._at_altitude(cfg, own):
                self._set_phase("ready")
            if self.phase == "ready" and self.pending_t0_ns is not None and now >= self.pending_t0_ns:
                self.t0_ns, self.pending_t0_ns = self.pending_t0_ns, None
                self._last_out = None
                if self._recover_t0_ns is not None:
                    _log.info("back in the mission (t0 %d) after: %s", self.t0_ns, self.last_error)
                self._recover_t0_ns = None
                self._set_phase("running")
            return
        self._control_tick(cfg, own, deadline_missed)

    def _control_tick(self, cfg: AgentConfig, own: AgentState, deadline_missed: bool) -> None:
        assert self.t0_ns is not None
        neighbours = self.states.neighbour_states()
        alive = self.liveliness.alive()
        if self.opts.lockstep:
            self._await_neighbours(cfg, self.clock.now_ns())
            neighbours = self.states.neighbour_states()
            alive = self.liveliness.alive()
        not_alive = [n for n in phase_law.all_neighbours(cfg) if str(n) not in alive]
        control_ns = self.clock.now_ns()
        out = self._compute_paused(cfg, own, neighbours, control_ns, not_alive)
        self.link.send_velocity_body(out.command_body_m_s)
        sent_ns = self.clock.now_ns()
        self._pause_publish(control_ns)
        period_s = (
            (control_ns - self._prev_control_ns) / 1e9 if self._prev_control_ns is not None else 0.0
        )
        self._prev_control_ns = control_ns
        nominal_s = 1.0 / cfg.rate_hz
        if out.holding and not (self._last_out is not None and self._last_out.holding):
            _log.warning("holding: %s", out.hold_reason)
        elif not out.holding and self._last_out is not None and self._last_out.holding:
            _log.info("resumed")
        self._last_out = out
        self._last_data_age_s = out.data_age_s
        self._stale = list(out.stale_neighbours)
        self._report_seq += 1
        report = ControlReport(
            agent_id=self.me,
            seq=self._report_seq,
            stamp_ns=control_ns,
            t_s=out.t_s,
            config_id=cfg.config_id,
            own_state=out.own_input,
            neighbours=out.neighbour_inputs,
            edges=out.edges,
            command_body_m_s=[float(x) for x in out.command_body_m_s],
            holding=out.holding,
            hold_reason=out.hold_reason,
            stale_neighbours=out.stale_neighbours,
            timing=LoopTiming(
                period_s=period_s,
                jitter_s=period_s - nominal_s if period_s else 0.0,
                compute_s=(sent_ns - control_ns) / 1e9,
                data_age_s=out.data_age_s,
                deadline_missed=deadline_missed,
            ),
            command_clipped=out.clipped,
            phase=out.phase,
            mission_t0_ns=self._mission_t0_ns,
            coast_body_m_s=self._coast_body_m_s,
        )
        self.control_pub.put(report)

    def _at_altitude(self, cfg: AgentConfig, own: AgentState) -> bool:
        if len(own.position_local_ned_m) != 3:
            return True  # no local altitude to check: rely on the vehicle
        error_m = own.position_local_ned_m[2] + cfg.altitude_m
        return abs(error_m) < READY_ALTITUDE_TOL_M and abs(own.velocity_ned_m_s[2]) < READY_CLIMB_TOL_M_S

    def _check_offboard(self, now_ns: int) -> None:
        since = self._offboard_since_ns
        if since is None or now_ns - since < MODE_GRACE_S * NS_PER_S:
            return
        if self.link.heartbeat_age_s() > LINK_LOST_S:
            raise VehicleError(f"vehicle {self.me}: no heartbeat for {self.link.heartbeat_age_s():.1f} s")
        if not self.link.in_offboard:
            raise VehicleError(f"vehicle {self.me} left OFFBOARD (now {self.link.mode_name})")

    def _vehicle_failed(self, reason: str) -> None:
        # Remember the mission to go back to (running, starting, or already recovering).
        if self.phase == "running" and self.t0_ns is not None:
            self._recover_t0_ns = self.t0_ns
        elif self.pending_t0_ns is not None:
            self._recover_t0_ns = self.pending_t0_ns
        self.t0_ns = self.pending_t0_ns = None
        self._offboard_since_ns = None
        self._last_out = None
        self._prev_control_ns = None
        self.commanded_hold = False
        self._stop_vehicle_now()
        self._set_phase("error", reason)

    def _stop_vehicle_now(self) -> None:
        """ArduPilot flies its last velocity for GUID_TIMEOUT (3 s by default) when setpoints stop,
        where PX4 holds after COM_OF_LOSS_T: leaving control, send it a zero velocity at once."""
        autopilot = self.link.autopilot
        if autopilot is None or not autopilot.takeoff_by_command or not self.link.in_offboard:
            return
        try:
            self.link.send_velocity_body((0.0, 0.0, 0.0))
        except VehicleError as exc:
            _log.warning("could not stop the vehicle: %s", exc)

    def _maybe_recover(self) -> None:
        """In error during a mission: takeoff -> start(the same t0) again, once the vehicle's
        heartbeat is fresh, at most once per RECOVER_PERIOD_S."""
        t0 = self._recover_t0_ns
        if t0 is None or self.config is None:
            return
        now = self.clock.now_ns()
        tried = self._recover_tried_ns
        if tried is not None and now - tried < RECOVER_PERIOD_S * NS_PER_S:
            return
        age = self.link.heartbeat_age_s()
        if age > HEARTBEAT_FRESH_S:
            return
        self._recover_tried_ns = now
        why = self.last_error
        _log.warning("vehicle heartbeat fresh (%.1f s): back into the mission (takeoff, start t0 %d)"
                     " after: %s", age, t0, why)
        try:
            self._begin_takeoff()
        except VehicleError as exc:
            self.last_error = f"recovery failed: {exc} (after: {why})"
            _log.error("%s", self.last_error)
            self._publish_status(force=True)
            return
        self.pending_t0_ns = t0

    # --- status --------------------------------------------------------------------------------

    def _publish_status(self, force: bool = False) -> None:
        now = self.clock.now_ns()
        state = self.reported_state()
        if not force and state == self._reported_state and now - self._last_status_ns < STATUS_PERIOD_S * NS_PER_S:
            return
        self._last_status_ns = now
        self._reported_state = state
        dropped = dict(self.counter.counts)
        dropped.update(self.link.stats.dropped_counts())
        injected = self.states.injected_drops
        if injected:
            dropped["injected_drop"] = injected  # --fault-drop: the experiment's own losses
        in_mission = self.phase == "running"
        t0 = self.t0_ns if in_mission else self.pending_t0_ns
        if t0 is None:
            t0 = self._recover_t0_ns  # in error: the mission it goes back to
        self.status_pub.put(
            AgentStatus(
                agent_id=self.me,
                stamp_ns=now,
                state=state,
                last_error=self.last_error or (self._last_out.hold_reason if state == "holding" and self._last_out else ""),
                config_id=self.config.config_id if self.config is not None else None,
                mission_t0_ns=t0,
                stale_neighbours=self._stale if in_mission else [],
                loop_rate_hz=self._loop_rate_hz(now),
                data_age_s=self._last_data_age_s if in_mission else 0.0,
                dropped=dropped,
                deadline_misses=self._deadline_misses,
                commanded_hold=self.commanded_hold and in_mission,
            )
        )

    def _loop_rate_hz(self, now_ns: int) -> float:
        # Ticks per second over the window since the previous status.
        ticks_then, ns_then = self._rate_ticks
        self._rate_ticks = (self._ticks, now_ns)
        elapsed = (now_ns - ns_then) / 1e9
        return (self._ticks - ticks_then) / elapsed if ns_then and elapsed > 0 else 0.0

    # --- shutdown ------------------------------------------------------------------------------

    def shutdown(self) -> None:
        """Leave the vehicle as --on-exit says, publish a last status, release Zenoh resources."""
        self.link.on_state = None
        action = self.opts.on_exit
        try:
            if self.phase in OFFBOARD_PHASES and self.link.armed:
                if action == "hold":
                    self.link.hold(retries=1)
                elif action == "land":
                    self.link.land(retries=1)
        except VehicleError as exc:
            _log.error("on exit (%s): %s", action, exc)
        self.phase = "stopped" if self.phase != "landed" else "landed"
        self.t0_ns = None
        try:
            self._publish_status(force=True)
        except SwarmError:
            pass
        worker = self._isolation_worker
        if worker is not None:
            worker.join(5.0)  # a release or an opening under way (the session is the slot's)
        for release in (self._endpoints, self.states):
            try:
                release.close()
            except Exception as exc:  # e.g. the session already closed: every release was tried
                _log.debug("release: %s", exc)

