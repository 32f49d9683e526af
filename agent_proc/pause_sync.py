"""The fleet-wide pause on Zenoh (part of agent_proc.agent.Agent).

Each running agent publishes its PauseWish on swarm/<fleet>/agent/<id>/pause and reads every
agent's (one Inbox over swarm/<fleet>/agent/*/pause, drained by the control tick: nothing is done
in a Zenoh callback). The decision is swarm.formation.pause.FleetClock's, the same pure code in
every agent: the fleet holds while any live agent wishes (a stale or lost neighbour, a ground
hold), the mission clock stands, and everyone resumes at the announced common instant.

A pause for silent neighbours coasts first: until their vehicles' failsafe (the wish's
coast_until_ns) every agent flies its last command of the law, then holds (_compute_paused).

Published: on every change, every tick while the fleet is paused, else every PAUSE_BEAT_S.
Forgotten: the wish of an agent whose liveliness token is gone.

Lockstep (deterministic): a tick at t_k decides on the messages stamped before t_k only, and
while paused first waits (wall time, lockstep_timeout_s at most, like the neighbours' states)
for the message of t_{k-1} of every live agent that is publishing every tick (it is paused), so
every agent decides on the same messages. The onset of a pause for a stale neighbour comes with
the fault, which no run repeats exactly; a ground hold is scheduled on the grid (at_ns), so
every agent wishes on the same tick.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

from swarm.clock import NS_PER_S
from swarm.formation import control
from swarm.formation.pause import FleetClock, PauseView
from swarm.messages import PauseWish
from swarm.net import keys, transport

if TYPE_CHECKING:
    from agent_proc.agent import Agent

__all__ = ["PauseSync", "PAUSE_BEAT_S", "RESUME_MARGIN_S", "RESUME_MARGIN_TICKS", "JOIN_WAIT_S", "PAUSE_WAIT_S"]

_log = logging.getLogger("agent")

PAUSE_BEAT_S = 0.5  # a running agent's PauseWish at least this often (a rejoiner's clock)
RESUME_MARGIN_TICKS = 5  # resume this many control periods after the last clear ...
RESUME_MARGIN_S = 0.25  # ... and (real time) at least this long: the transport's latency
JOIN_WAIT_S = 1.0
PAUSE_WAIT_S = 1.0  # lockstep: wall seconds to wait for a paused agent's message of the last tick  # a process that joins a running mission holds this long for the fleet's clock


class PauseSync:
    """Agent's fleet-pause methods (a mixin: it uses the Agent's state)."""

    def _open_pause(self: Agent, session: Any, keep: Any) -> None:
        """The pause's endpoints (at construction and again after a rejoin)."""
        f, me = self.fleet, self.me
        publisher = transport.BlockingPublisher if self.opts.lockstep else transport.ReliablePublisher
        self.pause_pub = keep(publisher(session, keys.agent_pause(f, me)))
        self.pause_in = keep(transport.Inbox(session, keys.all_agent_pauses(f), PauseWish, self.counter))

    def _init_pause(self: Agent) -> None:
        self.fleet_clock: FleetClock | None = None
        self._pause_pending: list[PauseWish] = []
        self._pause_seq = 0
        self._pause_last: tuple | None = None
        self._pause_sent_ns = 0
        self._pause_cause = ""
        self._pause_joined_ns = 0
        self._pause_late: set[int] = set()
        self._mission_t0_ns: int | None = None  # the epoch the last tick's law took
        self._law_body_m_s: list[float] | None = None  # the last command of the law (a coast flies it)
        self._coast_body_m_s: list[float] | None = None  # what the last tick coasted with (its report)

    def _clock_for(self: Agent, t0_ns: int, now_ns: int) -> FleetClock:
        clock = self.fleet_clock
        if clock is None or clock.t0_ns != t0_ns:
            period = self.period_ns()
            margin = RESUME_MARGIN_TICKS * period
            if not self.opts.lockstep:
                margin = max(margin, int(RESUME_MARGIN_S * NS_PER_S))
            clock = self.fleet_clock = FleetClock(self.me, t0_ns, period, margin, self._setpoint_loss_ns())
            self._pause_cause = ""
            self._law_body_m_s = None
            self._pause_last = None
            self._pause_joined_ns = now_ns
        return clock

    def _setpoint_loss_ns(self: Agent) -> int | None:
        """How long our vehicle flies its last setpoint if we fall silent: the autopilot's
        setpoint-loss failsafe (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT) at the value the
        conventions take it to have (swarm.mavlink.px4 / ardupilot; not read from the vehicle)."""
        autopilot = self.link.autopilot
        loss_s = autopilot.setpoint_timeout_s if autopilot is not None else 0.0
        return int(loss_s * NS_PER_S) if loss_s > 0 else None

    def _pause_feed(self: Agent, clock: FleetClock, now_ns: int) -> None:
        """Take the messages that decide this tick (lockstep: those stamped before it)."""
        if self.opts.lockstep and clock.paused:
            self._await_pauses(clock, now_ns)
        pending = self._pause_pending
        pending.extend(msg for _key, msg in self.pause_in.drain())
        if self.opts.lockstep:
            use = sorted((m for m in pending if m.stamp_ns < now_ns), key=lambda m: m.stamp_ns)
            self._pause_pending = [m for m in pending if m.stamp_ns >= now_ns]
        else:
            use, self._pause_pending = pending, []
        for msg in use:
            clock.observe(msg)
            self._pause_late.discard(msg.agent_id)
        alive = self.liveliness.alive()
        for other in list(clock.others):
            if str(other) not in alive:
                clock.forget(other)

    def _await_pauses(self: Agent, clock: FleetClock, now_ns: int) -> None:
        """Lockstep, paused: wait until every live agent that publishes every tick (it is paused
        too) has sent the message of the previous tick."""
        period = self.period_ns()
        deadline = time.monotonic() + min(self.opts.lockstep_timeout_s, PAUSE_WAIT_S)
        while not self.stop.is_set():
            self._pause_pending.extend(msg for _key, msg in self.pause_in.drain())
            newest: dict[int, PauseWish] = {}
            for m in self._pause_pending:
                if m.t0_ns == clock.t0_ns and m.stamp_ns < now_ns:
                    if m.agent_id not in newest or m.stamp_ns > newest[m.agent_id].stamp_ns:
                        newest[m.agent_id] = m
            alive = self.liveliness.alive()
            missing = []
            for other, wish in clock.others.items():
                if str(other) not in alive or other in self._pause_late:
                    continue
                got = newest.get(other)
                if got is not None and got.stamp_ns >= now_ns - period:
                    continue
                last = got if got is not None else wish
                if last.paused and last.stamp_ns >= now_ns - 2 * period:
                    missing.append(other)
            if not missing:
                return
            if time.monotonic() >= deadline:
                _log.warning("lockstep: no pause message of agents %s for the previous tick", missing)
                self._pause_late.update(missing)
                return
            time.sleep(0.0005)

    def _pause_view(
        self: Agent, now_ns: int, cause: str | None = None, coast_until_ns: int | None = None
    ) -> PauseView:
        """The fleet's pause at this tick (cause: this agent's own wish; None = as before;
        coast_until_ns: a new wish's coast)."""
        assert self.t0_ns is not None
        clock = self._clock_for(self.t0_ns, now_ns)
        if cause is None:
            self._pause_feed(clock, now_ns)
            cause = self._pause_cause
        self._pause_cause = cause
        view = clock.step(now_ns, cause, coast_until_ns)
        if (
            not view.paused
            and not clock.heard
            and now_ns - self.t0_ns > JOIN_WAIT_S * NS_PER_S
            and now_ns - self._pause_joined_ns < JOIN_WAIT_S * NS_PER_S
        ):
            # Joined a mission under way (a restarted process): wait for the fleet's clock.
            return PauseView(paused=True, mission_ns=view.mission_ns, cause="waiting for the fleet's clock")
        return view

    def _compute_paused(
        self: Agent, cfg: Any, own: Any, neighbours: Any, control_ns: int, not_alive: list[int]
    ) -> control.ControlOutput:
        """The tick's command with the fleet pause: the law on the fleet's mission clock, or a
        hold while the fleet is paused (hold reason "fleet pause: agent i: why").

        A pause for silent neighbours first coasts: their vehicles fly their last setpoint until
        their failsafe (the wish's coast_until_ns: last state + setpoint-loss time), so every
        agent flies its own last command of the law until then, and the whole fleet moves as
        the silent vehicles do (a constant velocity each: over the paper square's 0.5 s, a
        similarity of the shape to within the law's curvature), then holds. The mission clock
        runs through the coast and stands from its end (swarm.formation.pause)."""
        commanded = self.commanded_hold

        def compute(view: PauseView) -> control.ControlOutput:
            reason = control.COMMANDED_HOLD if commanded else ""
            coast = None
            if view.paused and not commanded:
                reason = f"{control.FLEET_PAUSE}: {view.cause}"
                if view.coasting(control_ns):
                    coast = self._law_body_m_s
            return control.compute_command(
                cfg, own, neighbours, control_ns, view.epoch_ns(control_ns),
                not_alive=not_alive, hold_reason=reason, coast_body_m_s=coast,
            )

        view = self._pause_view(control_ns)
        out = compute(view)
        cause = self._own_cause(out, commanded, [] if cfg.pause_for_lost else not_alive)
        if cause != self._pause_cause:
            assert self.fleet_clock is not None
            silent = {j: neighbours[j].stamp_ns for j in out.stale_neighbours if j in neighbours}
            coast_until = self.fleet_clock.coast_until(silent) if cause and not commanded else None
            again = self._pause_view(control_ns, cause, coast_until)
            if again != view:
                view, out = again, compute(again)
        self._mission_t0_ns = view.epoch_ns(control_ns)
        coasted = out.holding and out.hold_reason.endswith(control.COASTING)
        self._coast_body_m_s = self._law_body_m_s if coasted else None
        if not out.holding:
            self._law_body_m_s = [float(x) for x in out.command_body_m_s]
        elif not coasted:
            self._law_body_m_s = None  # a coast flies the command of the tick just before, no older
        return out

    @staticmethod
    def _own_cause(out: control.ControlOutput, commanded: bool, local_only: list[int] = ()) -> str:
        """This agent's wish from its tick: a ground hold, or stale or lost neighbours (not those
        in local_only: lost neighbours when the scenario re-forms instead, AgentConfig.pause_for_lost;
        this agent still holds for them, the fleet does not)."""
        if commanded:
            return "ground hold"
        stale = [j for j in out.stale_neighbours if j not in local_only]
        if stale:
            return f"neighbours {stale} stale or lost"
        return ""

    def _pause_publish(self: Agent, now_ns: int) -> None:
        clock = self.fleet_clock
        if clock is None:
            return
        msg = clock.message(now_ns, self._pause_seq + 1)
        content = (msg.wishing, msg.cause, msg.since_ns, msg.clear_ns, msg.anchor_ns, msg.paused, msg.resume_at_ns)
        beat = now_ns - self._pause_sent_ns >= PAUSE_BEAT_S * NS_PER_S
        if content == self._pause_last and not msg.paused and not beat:
            return
        if content != self._pause_last:
            if msg.paused and not (self._pause_last and self._pause_last[5]):
                _log.warning("fleet pause: %s", clock.view.cause)
            elif not msg.paused and self._pause_last and self._pause_last[5]:
                _log.info("fleet resumed at mission t = %.3f s", clock.view.mission_ns / 1e9)
        self._pause_seq += 1
        self._pause_last = content
        self._pause_sent_ns = now_ns
        self.pause_pub.put(msg)
