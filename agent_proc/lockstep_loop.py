"""The agent's loop in lockstep simulated time (part of agent_proc.agent.Agent).

In lockstep the plant owns time: it steps one control period only when every vehicle's
setpoint for the current instant is in. So each tick waits for the telemetry of its instant,
then for the neighbours' states of that instant, and ends with exactly one setpoint stamped
with it. The real-time loop is Agent.run; both run the same Agent.tick.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

from swarm.clock import NS_PER_S, SIM_EPOCH_NS
from swarm.errors import VehicleError
from swarm.formation import phase_law
from swarm.messages import AgentConfig

if TYPE_CHECKING:
    from agent_proc.agent import Agent

__all__ = ["LockstepLoop", "SETPOINT_RESEND_S"]

_log = logging.getLogger("agent")

SETPOINT_RESEND_S = 0.25  # wall seconds without the next instant before a resend
ISOLATION_POLL_S = 0.05  # with isolation faults possible: how often a wait looks at the switch


class LockstepLoop:
    """Agent's lockstep methods (a mixin: it uses the Agent's state)."""

    def run_lockstep(self: Agent) -> int:
        """Lockstep: tick on the plant's sim time, each tick closed by exactly one setpoint.

        Until the agent holds its configuration and the mission schedule (a takeoff or start
        command), it ticks on wall time and sends nothing: sim time stands while the ground
        station uploads. From then on each tick waits for the telemetry of its instant
        (clock.sleep_until_ns) and ends with one setpoint stamped with that instant: the control
        law's, or a bare tick (link.send_tick) when this agent does not fly, so the plant never
        waits on an idle agent. The plant advances one period per step, so the next tick is
        this tick's instant + period (telemetry of the next instant may arrive during this tick,
        once our setpoint is out: the clock is read once, at the tick's start); after a drop
        (the plant went on without us) the next tick is the plant's current instant.
        """
        self._publish_status(force=True)
        clock = self.clock
        next_ns = clock.now_ns()
        while not self.stop.is_set():
            if not self._engaged:
                self.stop.wait(self.period_ns() / NS_PER_S)
                if self.stop.is_set():
                    break
                tick_ns = clock.now_ns()
                self.tick()
                self._engaged = self.config is not None and (
                    self.phase not in ("waiting_config", "configured") or self.pending_t0_ns is not None
                )
                if self._engaged:
                    self._close_tick(tick_ns)
                    next_ns = tick_ns + self.period_ns()
                continue
            poll_s = ISOLATION_POLL_S if self._isolation is not None else SETPOINT_RESEND_S
            resend_at = time.monotonic() + SETPOINT_RESEND_S
            while not self.stop.is_set():
                # Sim time may stand at a fault gate that waits for our isolation or rejoin.
                self._isolation_step()
                if clock.wait_until_ns(next_ns, poll_s):
                    break
                if time.monotonic() >= resend_at:
                    # No telemetry of the next instant: a datagram (our setpoint, or the plant's
                    # telemetry) may have been lost; the same setpoint again is harmless.
                    self.link.resend_setpoint()
                    resend_at = time.monotonic() + SETPOINT_RESEND_S
            if self.stop.is_set():
                break
            tick_ns = clock.now_ns()
            self.tick()
            self._close_tick(tick_ns)
            next_ns = tick_ns + self.period_ns()
        return 0

    def _close_tick(self: Agent, tick_ns: int) -> None:
        """Lockstep: the tick ends with a setpoint stamped with its instant (a bare tick if the
        tick sent none)."""
        if self.link.setpoints_sent == self._setpoints_at_tick:
            try:
                self.link.send_tick((tick_ns - SIM_EPOCH_NS) // 1_000_000)
            except VehicleError as exc:
                _log.warning("lockstep tick: %s", exc)

    def _await_neighbours(self: Agent, cfg: AgentConfig, t_ns: int) -> None:
        """Lockstep: before computing the tick at t_ns, wait until each live neighbour's state
        for t_ns is here. Waited for: neighbours whose last state is from the previous tick (they
        are publishing); not: those whose liveliness is gone or that stopped publishing (the
        staleness logic, in sim time, decides the hold). A neighbour that does not come within
        lockstep_timeout_s of wall time is waited out once and not again until it catches up."""
        period = self.period_ns()
        deadline = time.monotonic() + self.opts.lockstep_timeout_s
        delay = 0.0002
        wanted = phase_law.all_neighbours(cfg)
        while not self.stop.is_set():
            states = self.states.neighbour_states()
            alive = self.liveliness.alive()
            missing = []
            for nid in wanted:
                st = states.get(nid)
                if st is not None and st.stamp_ns >= t_ns:
                    self._late_neighbours.discard(nid)
                    continue
                if str(nid) not in alive or nid in self._late_neighbours:
                    continue
                if st is not None and st.stamp_ns < t_ns - period:
                    continue  # not publishing (error, stopped): nothing to wait for
                missing.append(nid)
            if not missing:
                return
            if time.monotonic() >= deadline:
                _log.warning(
                    "lockstep: no state of neighbours %s for sim t = %.3f s within %g s (wall):"
                    " computing without them", missing, (t_ns - SIM_EPOCH_NS) / 1e9,
                    self.opts.lockstep_timeout_s,
                )
                self._late_neighbours.update(missing)
                return
            time.sleep(delay)
            delay = min(delay * 2, 0.005)
