"""The agent process body: `run(options) -> int` opens the session, connects the vehicle and
runs the Agent's lifecycle and loop until stop is set.

Before the Agent exists the process reports its own early states on agent/<id>/status
("starting", "connecting", then "stopped" or "error" if the vehicle never answered), so the
ground station can tell a process that is up from a vehicle that is missing.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

from agent_proc.agent import Agent, AgentOptions
from agent_proc.isolation import IsolationSwitch, SessionSlot
from swarm.clock import SIM_EPOCH_NS, Clock, LockstepClock, WallClock
from swarm.errors import VehicleError
from swarm.mavlink.link import VehicleLink
from swarm.messages import AgentStatus
from swarm.net import keys, transport

__all__ = ["run"]

_log = logging.getLogger("agent")


def _connect_vehicle(link: VehicleLink, opts: AgentOptions, stop: threading.Event) -> bool:
    """Wait for the vehicle's heartbeat and first state, logging a clear reason meanwhile."""
    deadline = time.monotonic() + opts.vehicle_timeout_s
    last_error = ""
    while not stop.is_set():
        try:
            link.wait_heartbeat(timeout_s=2.0)
            link.wait_state(timeout_s=3.0)
            return True
        except VehicleError as exc:
            if str(exc) != last_error:
                _log.warning("%s (retrying)", exc)
                last_error = str(exc)
        if opts.vehicle_timeout_s > 0 and time.monotonic() > deadline:
            raise VehicleError(f"{last_error} (gave up after {opts.vehicle_timeout_s:g} s)")
    return False


def run(
    options: AgentOptions,
    *,
    stop: threading.Event | None = None,
    clock: Clock | None = None,
    isolation: IsolationSwitch | None = None,
) -> int:
    """Session, vehicle, lifecycle, loop; blocks until stop is set. Returns the exit code:
    0 stopped on request, 1 the vehicle never answered. isolation: the launcher's isolate /
    rejoin requests (agent_proc.isolation; the session is then closed and opened again)."""
    opts = options
    stop = stop or threading.Event()
    if clock is None:
        # Lockstep: the agent's time is the plant's (its telemetry moves the clock); the link
        # keeps the wall clock for receive times and heartbeat ages.
        clock = LockstepClock(stop) if opts.lockstep else WallClock()
    link_clock = WallClock() if isinstance(clock, LockstepClock) else clock
    keys.validate_fleet(opts.fleet)
    started = time.monotonic()
    with (
        SessionSlot(opts.zenoh, lease_ms=transport.AGENT_LEASE_MS) as slot,
        contextlib.ExitStack() as early,
    ):
        session = slot.open()
        status_pub = early.enter_context(
            transport.ReliablePublisher(session, keys.agent_status(opts.fleet, opts.agent_id))
        )

        def early_status(state: str, error: str = "") -> None:
            status_pub.put(
                AgentStatus(agent_id=opts.agent_id, stamp_ns=clock.now_ns(), state=state, last_error=error)  # type: ignore[arg-type]
            )

        session_s = time.monotonic() - started
        early_status("starting")
        link = VehicleLink(
            opts.mavlink,
            out=opts.mavlink_out,
            system_id=opts.vehicle_sysid,
            key=opts.mavlink_key,
            clock=link_clock,
            autopilot=opts.autopilot,
            sim_epoch_ns=SIM_EPOCH_NS if opts.lockstep else None,
            # Real time: the loop reads the link between its ticks (one thread waking per datagram
            # and per tick, not two: issue 14). Lockstep waits on sim time, which the telemetry
            # moves: a reader thread keeps moving it while the loop waits.
            reader_thread=opts.lockstep,
        )
        with link:
            early_status("connecting")
            try:
                if not _connect_vehicle(link, opts, stop):
                    early_status("stopped")
                    return 0
            except VehicleError as exc:
                _log.error("%s", exc)
                early_status("error", str(exc))
                return 1
            vs = link.state()
            _log.info(
                "vehicle %s connected on %s: %s, %s, position from %s (%.1f s after the start, the"
                " Zenoh session took %.1f s)",
                link.system_id, opts.mavlink, "armed" if link.armed else "disarmed", link.mode_name,
                vs.geodetic_source if vs else "?", time.monotonic() - started, session_s,
            )
            early.close()  # from here on the Agent publishes the status
            with Agent(opts, session, link, clock=clock, stop=stop, sessions=slot, isolation=isolation) as agent:
                return agent.run()
