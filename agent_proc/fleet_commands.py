"""How an agent carries out fleet commands (part of agent_proc.agent.Agent).

takeoff, start (t0), hold, resume, stop, land: each is refused or accepted by
agent_proc.lifecycle.refusal for the agent's phase, then carried out here and acked with a note;
a scheduled command (lockstep: FleetCommand.at_ns) is acked when it comes and applied on the
first tick at or after its instant.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from agent_proc.lifecycle import refusal
from swarm.clock import NS_PER_S, SIM_EPOCH_NS
from swarm.errors import VehicleError
from swarm.messages import FleetCommand

if TYPE_CHECKING:
    from agent_proc.agent import Agent

__all__ = ["FleetCommands", "TAKEOFF_GROUND_M"]

_log = logging.getLogger("agent")

TAKEOFF_GROUND_M = 0.3  # below this height above home an ArduPilot vehicle takes off by command


def _no_ack(*_args: object) -> None:
    """The reply of a scheduled command, which was acked when it came."""


class FleetCommands:
    """Agent's fleet-command methods (a mixin: it uses the Agent's state)."""

    def _schedule(self: Agent, cmd: FleetCommand) -> None:
        """A command for a later instant (the lockstep schedule): acked now, applied on the
        first tick at or after cmd.at_ns (then refused or not as at that tick, in the log)."""
        if any(c.cmd_id == cmd.cmd_id for c in self._scheduled):
            self.commands.ack(cmd, True, "already scheduled")
            return
        self._scheduled.append(cmd)
        at_s = (cmd.at_ns - SIM_EPOCH_NS) / NS_PER_S if cmd.at_ns is not None else 0.0
        _log.info("%s scheduled at sim t = %.3f s", cmd.kind, at_s)
        self.commands.ack(cmd, True, f"scheduled at sim t = {at_s:.3f} s")

    def _on_command(self: Agent, cmd: FleetCommand, ack: bool = True) -> None:
        # A scheduled command was acked when it came: its outcome goes to the log only.
        reply = self.commands.ack if ack else _no_ack
        why = refusal(
            cmd.kind,
            self.phase,
            has_config=self.config is not None,
            t0_ns=cmd.t0_ns,
            running_t0_ns=self.t0_ns if self.phase == "running" else None,
        )
        if why:
            _log.warning("refused %s: %s", cmd.kind, why)
            reply(cmd, False, why)
            return
        try:
            note = getattr(self, f"_cmd_{cmd.kind}")(cmd)
        except VehicleError as exc:
            self.last_error = str(exc)
            _log.error("%s failed: %s", cmd.kind, exc)
            reply(cmd, False, str(exc))
            return
        _log.info("%s accepted%s", cmd.kind, f" ({note})" if note else "")
        reply(cmd, True, note or "")

    def _begin_takeoff(self: Agent) -> str:
        if self.phase in ("arming", "taking_off", "ready"):
            return f"already {self.phase}"
        autopilot = self.link.autopilot
        if autopilot is not None and autopilot.takeoff_by_command:
            return self._begin_takeoff_by_command()
        self.link.arm(retries=2)
        self.last_error = ""
        self._offboard_since_ns = None
        self._set_phase("arming")
        return ""

    def _begin_takeoff_by_command(self: Agent) -> str:
        """ArduPilot: GUIDED, arm, MAV_CMD_NAV_TAKEOFF to the mission altitude (on the ground);
        airborne already (after a stop or an error), GUIDED and the velocity climb as on PX4."""
        assert self.config is not None
        self.link.set_mode_offboard(retries=2)
        self.link.arm(retries=2)
        state = self.link.state()
        on_ground = state is None or state.relative_alt_m < TAKEOFF_GROUND_M
        if on_ground:
            self.link.takeoff(self.config.altitude_m, retries=2)
        self._climb_by_command = on_ground
        self.last_error = ""
        self._offboard_since_ns = self.clock.now_ns()
        self._set_phase("taking_off")
        return "take-off command" if on_ground else "airborne: climbing by setpoints"

    def _cmd_takeoff(self: Agent, cmd: FleetCommand) -> str:
        note = self._begin_takeoff()
        if self._recover_t0_ns is not None and self.pending_t0_ns is None:
            # In error during a mission a takeoff is the recovery: it goes on to start(t0).
            self.pending_t0_ns = self._recover_t0_ns
            note = note or f"back into the mission (t0 {self._recover_t0_ns})"
        return note

    def _cmd_start(self: Agent, cmd: FleetCommand) -> str:
        assert cmd.t0_ns is not None
        if self.phase == "running":
            return "already running"
        note = self._begin_takeoff() if self.phase not in ("arming", "taking_off", "ready") else ""
        self.pending_t0_ns = cmd.t0_ns
        late_s = (self.clock.now_ns() - cmd.t0_ns) / 1e9
        if self.phase != "ready":
            note = "taking off first"
        elif late_s > 0:
            note = f"joining at t = {late_s:.2f} s"
        return note

    def _cmd_hold(self: Agent, cmd: FleetCommand) -> str:
        self.commanded_hold = True
        return ""

    def _cmd_resume(self: Agent, cmd: FleetCommand) -> str:
        was = self.commanded_hold
        self.commanded_hold = False
        out = self._last_out
        if out is not None and out.stale_neighbours:
            return f"still holding: stale neighbours {out.stale_neighbours}"
        return "" if was else "was not holding"

    def _cmd_stop(self: Agent, cmd: FleetCommand) -> str:
        if self.phase == "stopped":
            return "already stopped"
        self._leave_mission()
        self.link.hold(retries=2)
        self._set_phase("stopped")
        return ""

    def _cmd_land(self: Agent, cmd: FleetCommand) -> str:
        if self.phase in ("landing", "landed"):
            return f"already {self.phase}"
        self._leave_mission()
        self.link.land(retries=2)
        self._set_phase("landing")
        return ""

    def _leave_mission(self: Agent) -> None:
        self._stop_vehicle_now()
        self._climb_by_command = False
        self.commanded_hold = False
        self._recover_t0_ns = None
        self.pending_t0_ns = None
        self.t0_ns = None
        self._offboard_since_ns = None
        self._last_out = None
        self._prev_control_ns = None
