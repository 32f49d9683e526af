"""The ground station's commands as typed functions: upload, takeoff, start, hold, resume, stop,
land, monitor, run. `run(options) -> int` is the typed entry; `__main__` only parses
arguments into `GroundOptions` and calls it.

Run flow (`run`): validate and design the scenario (nothing is sent before it passes) ->
check the fleet (every scenario agent alive by liveliness; extras reported) -> publish the
design -> upload every agent its own share (all must ack) -> takeoff (all must ack) -> wait
until every agent reports "ready" -> start with a common t0 = now + start delay -> monitor
until t0 + duration (rejoining agents that come back or fail mid-mission) -> stop (-> land
with --land).

Interrupts: SIGINT/SIGTERM set a stop event that every wait checks. In `run`, once the
takeoff has been sent, an interrupt sends stop to the fleet before exiting (130): `run` owns
the mission it started. Every other command just exits (`monitor` with 0, since it is
open-ended; the others with 130); the fleet keeps flying its uploaded mission, and a new
ground station can monitor, hold or stop it later.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO

from ground_station.mission import Mission, configs_of_record, prepare_mission
from ground_station.monitor import Monitor, Screen
from ground_station.phase_upload import upload_phase
from ground_station.rejoin import Rejoiner
from ground_station.results import (
    EXIT_AGENTS,
    EXIT_OK,
    AgentsMissing,
    CommandReport,
    GroundError,
    NoAgents,
    UploadReport,
    id_list,
    match_fleet,
)
from ground_station.station import (
    AIRBORNE_STATES,
    DEFAULT_RETRIES,
    DEFAULT_TIMEOUT_S,
    GroundStation,
)
from swarm.clock import NS_PER_S, SIM_EPOCH_NS
from swarm.errors import SwarmError
from swarm.messages import AgentConfig, DesignRecord
from swarm.net import keys
from swarm.net.mission import MissionService
from swarm.net.transport import ZenohOptions

__all__ = [
    "COMMANDS",
    "SCENARIO_REQUIRED",
    "GroundOptions",
    "Interrupted",
    "NotConfigured",
    "run",
    "upload_mission",
    "start_mission",
    "check_fleet",
    "EXIT_INTERRUPTED",
]

COMMANDS = ("upload", "takeoff", "start", "hold", "resume", "stop", "land", "monitor", "run", "phase")
SCENARIO_REQUIRED = frozenset({"upload", "start", "run"})
EXIT_INTERRUPTED = 130
_UNCONFIGURED = frozenset({"starting", "connecting", "waiting_config"})


@dataclass
class GroundOptions:
    command: str
    fleet: str
    scenario: Path | None = None
    duration_s: float | None = None
    timeout_s: float = DEFAULT_TIMEOUT_S
    retries: int = DEFAULT_RETRIES
    rejoin: bool = True
    wait_agents_s: float = 10.0
    ready_timeout_s: float = 60.0
    start_delay_s: float = 1.0
    land: bool = False
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    lockstep: bool = False  # sim time from the plant's clock key; the schedule sent up front
    phase_file: Path | None = None  # phase: the phase to upload (ground_station.phase_upload)
    at_s: float | None = None  # phase: its switch instant (mission time)
    margin_s: float = 1.0  # phase: refused unless the switch is this far ahead


class Interrupted(GroundError):
    """SIGINT/SIGTERM during a command."""

    exit_code = EXIT_INTERRUPTED


class NotConfigured(GroundError):
    """A start asked of agents that have no configuration yet."""

    exit_code = EXIT_AGENTS


class _Out:
    """stdout for tables and progress, stderr for warnings."""

    def __init__(self, out: IO[str], err: IO[str]) -> None:
        self.out, self.err = out, err

    def say(self, text: str = "") -> None:
        self.out.write(text + "\n")
        self.out.flush()

    def table(self, title: str, lines: list[str]) -> None:
        self.say(title)
        for line in lines:
            self.say("  " + line)

    def warn(self, text: str) -> None:
        self.err.write(f"swarm-ground: {text}\n")
        self.err.flush()


# How long the fleet check lets the set of live agents hold still before it names the extras.
EXTRAS_SETTLE_S = 1.0

# How long takeoff waits for agents that acked an upload to report "configured".
CONFIGURED_WAIT_S = 10.0


def check_fleet(
    station: GroundStation, expected: tuple[int, ...], wait_s: float, out: _Out | None = None
) -> set[int]:
    """Every scenario agent must be alive (waits up to wait_s); extras are reported only.

    Once every scenario agent is alive, the set must also hold still for EXTRAS_SETTLE_S before
    the extras are named: a fresh session learns each peer's token as it connects to that peer,
    one after the other, so the scenario's agents can all be there before agent N+1 is (seen
    in a clean-clone run: an upload of agents 1-3 did not note the live agent 4)."""
    alive = station.wait_for_agents(expected, wait_s)
    if set(expected) <= alive and out is not None:
        alive = station.discover_agents(3 * EXTRAS_SETTLE_S, settle_s=EXTRAS_SETTLE_S)
    match = match_fleet(expected, alive)
    if out is not None:
        for note in match.notes(station.fleet):
            out.warn(note)
    if station.stop_event.is_set():
        raise Interrupted("interrupted while waiting for the agents")
    if not match.ok:
        raise AgentsMissing(station.fleet, match.missing)
    return set(match.alive)


def upload_mission(
    station: GroundStation,
    mission: Mission,
    *,
    wait_agents_s: float,
    out: _Out | None = None,
    configs: dict[int, AgentConfig] | None = None,
) -> UploadReport:
    """Fleet check, design publication, upload (every agent must ack, else UploadFailed).

    `configs` overrides the mission's (a test crafts a bad one to see the refusal).
    """
    check_fleet(station, mission.agent_ids, wait_agents_s, out)
    station.publish_design(mission.record)
    report = station.upload(configs if configs is not None else mission.configs)
    if out is not None:
        out.table(
            f"upload of config {mission.config_id} ({mission.name}) to fleet {station.fleet}:",
            report.table(),
        )
    return station.require_uploaded(report)


def _command(
    station: GroundStation,
    out: _Out | None,
    kind: str,
    ids: Iterable[int] | None,
    *,
    t0_ns: int | None = None,
    expect: Iterable[int] | None = None,
    at_ns: int | None = None,
) -> CommandReport:
    """Send a command and print its ack table."""
    report = station.command(kind, ids, t0_ns=t0_ns, expect=expect, at_ns=at_ns)
    if out is not None:
        extra = ""
        if report.t0_ns is not None:
            extra = f" t0 {time.strftime('%H:%M:%S', time.localtime(report.t0_ns / NS_PER_S))}"
            extra += f".{(report.t0_ns // 1_000_000) % 1000:03d}"
        out.table(f"{kind}{extra} ({report.cmd_id}):", report.table())
    return report


def start_mission(
    station: GroundStation,
    ids: tuple[int, ...],
    *,
    ready_timeout_s: float,
    start_delay_s: float,
    out: _Out | None = None,
    rejoiner: Rejoiner | None = None,
    on_takeoff: Callable[[], None] | None = None,
) -> int:
    """takeoff (those not airborne) -> wait "ready" -> start with t0 = now + delay; return t0.

    Refuses (NotConfigured) agents that report no configuration.
    """
    statuses = _wait_statuses(station, ids, 3.0)
    # Right after an upload the agents' "configured" status may still be on its way: an agent
    # acks from its session's thread and takes the configuration on its next tick, and publishes
    # the transition then (and at 2 Hz anyway). Give it CONFIGURED_WAIT_S: a loop held up (seen
    # in containers: a status put blocked ~5 s on a link that had not come up) is still coming.
    deadline = time.monotonic() + CONFIGURED_WAIT_S
    while True:
        unconfigured = sorted(
            aid for aid in ids if aid in statuses and statuses[aid].state in _UNCONFIGURED
        )
        if not unconfigured or time.monotonic() >= deadline or station.stop_event.is_set():
            break
        station.stop_event.wait(0.05)
        statuses = {aid: st for aid, (st, _) in station.statuses().items()}
    if unconfigured:
        if len(unconfigured) == 1:
            word, states = "agent", statuses[unconfigured[0]].state
        else:
            word = "agents"
            states = ", ".join(f"{aid} {statuses[aid].state}" for aid in unconfigured)
        raise NotConfigured(
            f"{word} {id_list(unconfigured)} not configured ({states}): upload a scenario first"
        )
    grounded = tuple(
        aid for aid in ids if aid not in statuses or statuses[aid].state not in AIRBORNE_STATES
    )
    since_ns = 0
    if grounded:
        takeoff = station.require_acked(_command(station, out, "takeoff", grounded))
        since_ns = takeoff.issued_ns
        if on_takeoff is not None:
            on_takeoff()
    if out is not None:
        out.say(f"waiting until agents {id_list(ids)} are ready (up to {ready_timeout_s:g} s)")
    tick = rejoiner.step if rejoiner is not None else None
    started = time.monotonic()
    station.wait_states(
        grounded, {"ready"}, ready_timeout_s, since_ns=since_ns, on_tick=tick, what="ready"
    )
    if out is not None:
        out.say(f"all agents ready after {time.monotonic() - started:.1f} s")
    t0_ns = station.clock.now_ns() + int(start_delay_s * NS_PER_S)
    station.require_acked(_command(station, out, "start", ids, t0_ns=t0_ns))
    return t0_ns


def takeoff_budget_s(altitude_m: float, margin_s: float = 2.0) -> float:
    """Sim seconds from a start command to "ready" at altitude_m, with a margin: the agent's
    setpoint stream before OFFBOARD, the climb at the P loop's speed limit, then its exponential
    tail into the ready tolerance (the agent's OFFBOARD_STREAM_S = 1 s and READY_ALTITUDE_TOL_M
    = 0.25 m; an executable does not import another, so they are restated here)."""
    from swarm.formation.control import ALTITUDE_GAIN_PER_S, MAX_CLIMB_M_S

    stream_s, ready_tol_m = 1.0, 0.25

    knee_m = MAX_CLIMB_M_S / ALTITUDE_GAIN_PER_S  # below this error the P loop is not saturated
    tol_m = ready_tol_m / 2
    if altitude_m > knee_m:
        climb_s = (altitude_m - knee_m) / MAX_CLIMB_M_S + math.log(knee_m / tol_m) / ALTITUDE_GAIN_PER_S
    else:
        climb_s = math.log(max(altitude_m, tol_m) / tol_m) / ALTITUDE_GAIN_PER_S
    return stream_s + climb_s + margin_s


def schedule_lockstep(
    station: GroundStation, mission: Mission, duration_s: float, *, out: _Out | None = None
) -> int:
    """Lockstep: the whole schedule before sim time moves. A start command with
    t0 = now + the take-off budget, on the lockstep grid (the agents take off on it and start
    at t0), and a stop scheduled at t0 + duration (FleetCommand.at_ns: the agents ack it at
    once and apply it on their first tick at or after that instant). Returns t0."""
    ids = mission.agent_ids
    rate_hz = float(mission.scenario.rate_hz) if mission.scenario is not None else 50.0
    period_ns = int(round(NS_PER_S / rate_hz))
    budget_s = takeoff_budget_s(float(mission.scenario.altitude_m) if mission.scenario is not None else 2.0)
    now = station.clock.now_ns()
    since = now - SIM_EPOCH_NS
    grid_ns = SIM_EPOCH_NS + -(-since // period_ns) * period_ns  # the next grid instant
    t0_ns = grid_ns + -(-int(budget_s * NS_PER_S) // period_ns) * period_ns
    if out is not None:
        out.say(
            f"lockstep: sim t = {since / NS_PER_S:.3f} s; start with t0 = sim t"
            f" {(t0_ns - SIM_EPOCH_NS) / NS_PER_S:.3f} s (take-off budget {budget_s:.2f} s)"
        )
    station.require_acked(_command(station, out, "start", ids, t0_ns=t0_ns))
    station.require_acked(_command(station, out, "stop", ids, at_ns=t0_ns + int(duration_s * NS_PER_S)))
    return t0_ns


def _wait_statuses(station: GroundStation, ids: tuple[int, ...], timeout_s: float) -> dict:
    """Latest status of each agent (waits up to timeout_s for agents not heard yet)."""
    deadline = time.monotonic() + timeout_s
    while True:
        latest = {aid: st for aid, (st, _) in station.statuses().items()}
        if all(aid in latest for aid in ids) or time.monotonic() >= deadline:
            return latest
        station.stop_event.wait(0.05)


def _install_signals(stop: threading.Event) -> Callable[[], None]:
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for sig, prev in old.items():
            signal.signal(sig, prev)

    return restore


def run(
    options: GroundOptions,
    *,
    out: IO[str] | None = None,
    err: IO[str] | None = None,
    mission: Mission | None = None,
) -> int:
    """Run one command; returns the exit code or raises a SwarmError (see results.exit_code_of)."""
    opts = options
    io = _Out(out or sys.stdout, err or sys.stderr)
    if opts.command not in COMMANDS:
        raise GroundError(f"unknown command {opts.command!r}")
    if mission is None and opts.scenario is not None and opts.command != "phase":
        # Validate and design before any session opens: a bad scenario sends nothing.
        mission = prepare_mission(opts.scenario, opts.fleet)
    if opts.command in SCENARIO_REQUIRED and mission is None:
        raise GroundError(f"{opts.command} needs a SCENARIO")
    with GroundStation.open(
        opts.fleet, opts.zenoh, timeout_s=opts.timeout_s, retries=opts.retries
    ) as station:
        restore = _install_signals(station.stop_event)
        follower = None
        if opts.lockstep:
            from swarm.net.simclock import SimClockFollower

            follower = SimClockFollower(station.session, opts.fleet, station.stop_event)
            if not follower.wait_first(max(opts.wait_agents_s, 5.0)):
                follower.close()
                restore()
                raise GroundError(
                    f"--lockstep: no clock on {keys.sim_clock(opts.fleet)} within"
                    f" {max(opts.wait_agents_s, 5.0):g} s: is the plant running with --lockstep?"
                )
            station.clock = follower.clock
        try:
            return _dispatch(station, opts, mission, io)
        except GroundError as exc:
            if station.stop_event.is_set() and not isinstance(exc, Interrupted):
                raise Interrupted(f"interrupted ({exc})") from exc
            raise
        finally:
            restore()
            if follower is not None:
                follower.close()


def _dispatch(station: GroundStation, opts: GroundOptions, mission: Mission | None, io: _Out) -> int:
    match opts.command:
        case "upload":
            assert mission is not None
            upload_mission(station, mission, wait_agents_s=opts.wait_agents_s, out=io)
            station.publish_design()
            return EXIT_OK
        case "start":
            assert mission is not None
            check_fleet(station, mission.agent_ids, opts.wait_agents_s, io)
            station.publish_design(mission.record)
            start_mission(
                station,
                mission.agent_ids,
                ready_timeout_s=opts.ready_timeout_s,
                start_delay_s=opts.start_delay_s,
                out=io,
            )
            return EXIT_OK
        case "monitor":
            return _monitor(station, opts, mission, io)
        case "run":
            assert mission is not None
            return _run_mission(station, opts, mission, io)
        case "phase":
            return upload_phase(station, opts, io)
    return _fleet_command(station, opts, mission, io)


def _fleet_command(
    station: GroundStation, opts: GroundOptions, mission: Mission | None, io: _Out
) -> int:
    """takeoff/hold/resume/stop/land: to the scenario's agents, or to every agent alive."""
    if mission is not None:
        alive = station.wait_for_agents(mission.agent_ids, opts.wait_agents_s)
        match = match_fleet(mission.agent_ids, alive)
        for note in match.notes(station.fleet):
            io.warn(note)
        # A safety command still goes to the agents that are there; the missing ones fail after.
        targets: tuple[int, ...] | None = tuple(a for a in mission.agent_ids if a in alive)
        expect = targets
    else:
        found = station.discover_agents(opts.wait_agents_s)
        if not found:
            raise NoAgents(station.fleet, opts.wait_agents_s)
        targets, expect = None, tuple(sorted(found))
        match = None
    if station.stop_event.is_set():
        raise Interrupted(f"interrupted before {opts.command}")
    if expect:
        station.require_acked(_command(station, io, opts.command, targets, expect=expect))
    if match is not None and not match.ok:
        raise AgentsMissing(station.fleet, match.missing)
    return EXIT_OK


def _monitor(station: GroundStation, opts: GroundOptions, mission: Mission | None, io: _Out) -> int:
    """Monitor (for --duration seconds, or until interrupted). With a scenario it also
    re-publishes the design and, with --rejoin, brings back agents that restart."""
    rejoiner = None
    if mission is not None:
        station.publish_design(mission.record)
        if opts.rejoin:
            rejoiner = _rejoiner_for_running_fleet(station, mission, opts)
    monitor = Monitor(
        station,
        expected=mission.agent_ids if mission is not None else (),
        record=mission.record if mission is not None else None,
        scenario=mission.name if mission is not None else "",
        duration_s=mission.duration_s if mission is not None else None,
        rejoiner=rejoiner,
        screen=Screen(io.out),
    )
    try:
        until = None
        if opts.duration_s is not None:
            until = station.clock.now_ns() + int(opts.duration_s * NS_PER_S)
        monitor.run(until)
    finally:
        monitor.close()
    return EXIT_OK


def _rejoiner_for_running_fleet(
    station: GroundStation, mission: Mission, opts: GroundOptions
) -> Rejoiner:
    """A restarted ground station adopts the fleet: agents alive now count as configured, and
    the mission stage and t0 come from their status."""
    rejoiner = Rejoiner(
        station, mission.configs, enabled=True, ready_timeout_s=opts.ready_timeout_s
    )
    alive = station.discover_agents(min(opts.wait_agents_s, 2.0))
    now = station.clock.now_ns()
    for aid in alive & set(mission.agent_ids):
        rejoiner.acked_ns[aid] = now
    statuses = _wait_statuses(station, mission.agent_ids, 1.0)
    t0 = station.mission_t0_ns(mission.agent_ids)
    states = {st.state for st in statuses.values()}
    if t0 is not None:
        rejoiner.stage, rejoiner.t0_ns = "started", t0
    elif states & AIRBORNE_STATES:
        rejoiner.stage = "airborne"
    elif states:
        rejoiner.stage = "configured"
    return rejoiner


def _run_mission(station: GroundStation, opts: GroundOptions, mission: Mission, io: _Out) -> int:
    duration_s = opts.duration_s if opts.duration_s is not None else mission.duration_s
    ids = mission.agent_ids
    rejoiner = Rejoiner(
        station,
        mission.configs,
        # Lockstep: the rejoiner judges on wall receive times and would act off the sim
        # timeline; the plant's barrier handles vehicles that leave and come back.
        enabled=opts.rejoin and not opts.lockstep,
        ready_timeout_s=opts.ready_timeout_s,
        log=lambda text: io.say(f"event: {text}"),
    )
    airborne = False

    def adopt(record: DesignRecord) -> None:
        """A phase uploaded in flight: re-publish it, and rejoin agents with it."""
        station.design = record
        if record.config_id is not None:
            threading.Thread(target=_adopt_configs, args=(rejoiner, record), daemon=True).start()

    service = MissionService(station.session, station.fleet, mission.record, on_newer=adopt)

    def took_off() -> None:
        nonlocal airborne
        airborne = True
        rejoiner.stage = "airborne"

    try:
        report = upload_mission(station, mission, wait_agents_s=opts.wait_agents_s, out=io)
        rejoiner.note_uploaded(report)
        rejoiner.stage = "configured"
        if opts.lockstep:
            t0_ns = schedule_lockstep(station, mission, duration_s, out=io)
            took_off()
        else:
            t0_ns = start_mission(
                station,
                ids,
                ready_timeout_s=opts.ready_timeout_s,
                start_delay_s=opts.start_delay_s,
                out=io,
                rejoiner=rejoiner,
                on_takeoff=took_off,
            )
        rejoiner.stage, rejoiner.t0_ns = "started", t0_ns
        rejoiner.log = lambda _text: None  # the monitor shows events from here on
        monitor = Monitor(
            station,
            expected=ids,
            record=mission.record,
            scenario=mission.name,
            duration_s=duration_s,
            t0_ns=t0_ns,
            rejoiner=rejoiner,
            screen=Screen(io.out),
        )
        try:
            last = monitor.run(t0_ns + int(duration_s * NS_PER_S))
        finally:
            monitor.close()
        if station.stop_event.is_set():
            raise Interrupted("interrupted")
    except GroundError as exc:
        if station.stop_event.is_set():
            if airborne:
                _stop_after_interrupt(station, ids, io)
                raise Interrupted(f"interrupted: stop sent to agents {id_list(ids)}") from exc
            raise Interrupted("interrupted before takeoff: nothing sent to fly") from exc
        raise
    finally:
        service.close()
    final_error = "-" if last.max_abs_error_m is None else f"{last.max_abs_error_m:.3f}"
    io.say(
        f"mission done after {duration_s:g} s: max |e| {final_error} m at the end;"
        f" rejoins {sum(rejoiner.rejoined.values())}"
    )
    station.stop_event.clear()
    # An agent lost during the mission (killed, hung) cannot ack: the survivors are stopped.
    ids = tuple(i for i in ids if i in station.alive_agents()) or ids
    if not opts.lockstep:  # lockstep: the stop was scheduled with the start
        station.require_acked(_command(station, io, "stop", ids))
    if opts.land:
        station.require_acked(_command(station, io, "land", ids))
    return EXIT_OK


def _adopt_configs(rejoiner: Rejoiner, record: DesignRecord) -> None:
    try:
        rejoiner.configs = configs_of_record(record)
    except SwarmError as exc:  # it was validated by the uploader: only a version skew lands here
        print(f"swarm-ground: cannot adopt the phase upload's design: {exc}", file=sys.stderr)


def _stop_after_interrupt(station: GroundStation, ids: tuple[int, ...], io: _Out) -> None:
    station.stop_event.clear()  # the waits inside the command must not be cut short
    report = _command(station, io, "stop", ids)
    if not report.ok:
        io.warn(f"after the interrupt: {report.reason()}")
