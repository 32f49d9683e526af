"""The ground station's Zenoh side: agents by liveliness, uploads, fleet commands, rejoin.

`GroundStation` holds one session's worth of ground-station I/O: its own liveliness token
(role "ground"), the watchers of the agents and recorders, the agents' status cache and the
design publisher. Every blocking call takes a timeout and returns a per-agent result table
(results.UploadReport / results.CommandReport); nothing here raises on a refusal except the
`require_*` helpers, which turn a bad table into the matching GroundError.

`Rejoiner` watches for agents that come back (a new liveliness token after a crash or a hang
past the lease) or that report "error" mid-mission (their vehicle failed safe), and brings them
into the mission without operator action: upload its configuration again if it lacks it, take
it off, wait until it is ready, start it with the mission's t0 (and hold it if the fleet is
holding). An agent that is back with the mission already running (same t0 and configuration)
is left alone.

Threads: Zenoh callbacks only append to queues (transport.Inbox / LatestCache ring channels);
everything is polled from the caller's thread. Uploads to several agents run in a small thread
pool (queries are independent), which keeps one slow agent from delaying the others.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh

from ground_station.results import (
    CommandNotAcked,
    CommandReport,
    CommandResult,
    NotReady,
    UploadFailed,
    UploadReport,
    UploadResult,
    id_list,
)
from swarm.clock import NS_PER_S, Clock, WallClock
from swarm.errors import NoAgentError, TransportError
from swarm.messages import AgentConfig, AgentStatus, DesignRecord, FleetCommand
from swarm.net import keys, transport

__all__ = [
    "GroundStation",
    "Rejoiner",
    "RejoinTask",
    "AIRBORNE_STATES",
    "DEFAULT_TIMEOUT_S",
    "DEFAULT_RETRIES",
]

DEFAULT_TIMEOUT_S = 2.0
DEFAULT_RETRIES = 2
AIRBORNE_STATES = frozenset({"ready", "running", "holding"})
IN_MISSION_STATES = frozenset({"running", "holding"})
# Backoff between uploads that found no queryable (a new peer is still discovering the agent).
_NO_AGENT_BACKOFF_S = (0.05, 0.5)  # first, most


def _int_ids(idents: Iterable[str]) -> set[int]:
    out = set()
    for ident in idents:
        try:
            out.add(int(ident))
        except ValueError:
            continue
    return out


class GroundStation:
    """Ground-station I/O on an open Zenoh session (see `GroundStation.open`)."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retries: int = DEFAULT_RETRIES,
        clock: Clock | None = None,
        ident: str | None = None,
    ) -> None:
        self.session = session
        self.fleet = keys.validate_fleet(fleet)
        self.timeout_s = float(timeout_s)
        self.retries = max(0, int(retries))
        self.clock = clock or WallClock()
        self.ident = ident or f"{os.getpid()}-{uuid.uuid4().hex[:4]}"
        self.drops = transport.DropCounter()
        self._closers: list[Callable[[], None]] = []
        self._token = transport.declare_alive(session, fleet, "ground", self.ident)
        self._closers.append(self._token.undeclare)
        self.agents = transport.LivelinessWatcher(session, fleet, "agent")
        self._closers.append(self.agents.close)
        self.recorders = transport.LivelinessWatcher(session, fleet, "recorder")
        self._closers.append(self.recorders.close)
        self.grounds = transport.LivelinessWatcher(session, fleet, "ground")
        self._closers.append(self.grounds.close)
        self._status = transport.LatestCache(
            session, keys.all_agent_status(fleet), AgentStatus, self.drops
        )
        self._closers.append(self._status.close)
        self._design_pub = transport.ReliablePublisher(session, keys.ground_design(fleet))
        self._closers.append(self._design_pub.close)
        self.design: DesignRecord | None = None
        self.design_published_ns: int | None = None
        self.stop_event = threading.Event()

    @classmethod
    @contextmanager
    def open(
        cls, fleet: str, opts: transport.ZenohOptions | None = None, **kwargs: Any
    ) -> Any:
        """Open a session, run a ground station on it, close both (even on error)."""
        with transport.open_session(opts) as session:
            station = cls(session, fleet, **kwargs)
            try:
                yield station
            finally:
                station.close()

    def close(self) -> None:
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:  # a half-closed session must not hide the original error
                pass
        self._closers.clear()

    # --- agents ----------------------------------------------------------------------------

    def alive_agents(self) -> set[int]:
        """Agent ids with a liveliness token right now."""
        return _int_ids(self.agents.alive())

    def wait_for_agents(self, expected: Iterable[int], timeout_s: float) -> set[int]:
        """Wait until every expected agent is alive (or the timeout); return the alive ids."""
        want = set(expected)
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            alive = self.alive_agents()
            if want <= alive or time.monotonic() >= deadline or self.stop_event.is_set():
                return alive
            self.stop_event.wait(0.02)

    def discover_agents(self, timeout_s: float, settle_s: float = 1.0) -> set[int]:
        """Agents alive in the fleet, when none is named: wait until the set has been stable
        for settle_s. A new peer session learns the tokens of each peer as it connects to it
        (multicast scouting, then gossip), which on a loaded machine spreads over a second."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        last: set[int] = set()
        stable_since = time.monotonic()
        while time.monotonic() < deadline and not self.stop_event.is_set():
            alive = self.alive_agents()
            if alive != last:
                last, stable_since = alive, time.monotonic()
            elif last and time.monotonic() - stable_since >= settle_s:
                break
            self.stop_event.wait(0.02)
        return self.alive_agents()

    def statuses(self) -> dict[int, tuple[AgentStatus, int]]:
        """Latest AgentStatus per agent with its receive time (drains the cache)."""
        return self._status.poll()

    def mission_t0_ns(self, ids: Iterable[int] | None = None) -> int | None:
        """The mission epoch the agents report (the most common mission_t0_ns), if any."""
        wanted = None if ids is None else set(ids)
        votes = Counter(
            st.mission_t0_ns
            for aid, (st, _) in self.statuses().items()
            if st.mission_t0_ns is not None and (wanted is None or aid in wanted)
        )
        return votes.most_common(1)[0][0] if votes else None

    # --- design ----------------------------------------------------------------------------

    def listeners_joined(self) -> bool:
        """Did a recorder or another ground station (a monitor) join since the last call?"""
        joined = any(alive for _id, alive, _ns in self.recorders.events())
        joined |= any(alive and ident != self.ident for ident, alive, _ns in self.grounds.events())
        return joined

    def publish_design(self, record: DesignRecord | None = None) -> None:
        """Publish (or re-publish) the design record, reliable, so it is recorded."""
        if record is not None:
            self.design = record
        if self.design is None:
            return
        now = self.clock.now_ns()
        # stamp_ns says when the design was published (each re-publication is stamped anew).
        self.design = msgspec.structs.replace(self.design, stamp_ns=now)
        self._design_pub.put(self.design)
        self.design_published_ns = now

    # --- upload ----------------------------------------------------------------------------

    def upload(
        self,
        configs: dict[int, AgentConfig] | Iterable[AgentConfig],
        *,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> UploadReport:
        """Upload each agent its own configuration through its queryable; one row per agent.

        A refusal is final (the agent said why); a missing agent or a timeout is retried.
        """
        cfgs = list(configs.values()) if isinstance(configs, dict) else list(configs)
        timeout = self.timeout_s if timeout_s is None else float(timeout_s)
        tries = self.retries if retries is None else max(0, int(retries))
        if not cfgs:
            return UploadReport(results=())
        with ThreadPoolExecutor(max_workers=min(8, len(cfgs))) as pool:
            results = list(pool.map(lambda c: self._upload_one(c, timeout, tries), cfgs))
        return UploadReport(results=tuple(sorted(results, key=lambda r: r.agent_id)))

    def _upload_one(self, cfg: AgentConfig, timeout_s: float, retries: int) -> UploadResult:
        """Up to retries + 1 tries that got an answer or timed out. "Nothing serves the key"
        (NoAgentError, at once) is not such a try: a session that just joined may see an
        agent's token before its queryable, so it backs off and asks again until timeout_s
        has passed since the first try, then reports the agent missing."""
        result, reason = "error", ""
        first = time.monotonic()
        backoff, most = _NO_AGENT_BACKOFF_S
        attempt = tries = 0
        while tries <= retries:
            attempt += 1
            if self.stop_event.is_set():
                return UploadResult(cfg.agent_id, "error", "interrupted", attempts=attempt)
            started = time.perf_counter()
            try:
                ack = transport.upload_config(self.session, self.fleet, cfg, timeout_s)
            except NoAgentError as exc:
                left = first + timeout_s - time.monotonic()
                if left <= 0:
                    waited = time.monotonic() - first
                    return UploadResult(
                        cfg.agent_id, "missing",
                        f"{exc}: still nothing after {attempt} tries over {waited:.1f} s",
                        None, attempt,
                    )
                self.stop_event.wait(min(backoff, left))
                backoff = min(2 * backoff, most)
                continue
            except TransportError as exc:
                tries += 1
                result, reason = "timeout", str(exc)
                continue
            tries += 1
            rtt_ms = (time.perf_counter() - started) * 1e3
            if not ack.ok:
                return UploadResult(
                    cfg.agent_id, "refused", ack.reason or "no reason given", rtt_ms, attempt
                )
            if ack.agent_id != cfg.agent_id or ack.config_id != cfg.config_id:
                result = "error"
                reason = (
                    f"ack names agent {ack.agent_id} config {ack.config_id}, expected agent"
                    f" {cfg.agent_id} config {cfg.config_id}"
                )
                continue
            return UploadResult(cfg.agent_id, "acked", "", rtt_ms, attempt, ack.config_id)
        return UploadResult(cfg.agent_id, result, reason, None, attempt)

    def require_uploaded(self, report: UploadReport) -> UploadReport:
        if not report.ok:
            raise UploadFailed(report)
        return report

    # --- commands --------------------------------------------------------------------------

    def command(
        self,
        kind: str,
        targets: Iterable[int] | None,
        *,
        t0_ns: int | None = None,
        expect: Iterable[int] | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> CommandReport:
        """Send a fleet command and collect one ack per agent (targets None: every agent,
        expecting `expect`, default the agents alive now)."""
        target_list = None if targets is None else sorted(set(targets))
        if expect is not None:
            expected = sorted(set(expect))
        elif target_list is not None:
            expected = target_list
        else:
            expected = sorted(self.alive_agents())
        issued_ns = self.clock.now_ns()
        cmd = FleetCommand(
            cmd_id=f"{kind}-{uuid.uuid4().hex[:12]}",
            kind=kind,  # type: ignore[arg-type]  # checked by the FleetCommand literal on encode
            issued_ns=issued_ns,
            t0_ns=t0_ns,
            targets=target_list,
        )
        acks = {}
        if expected:
            acks = transport.send_command(
                self.session,
                self.fleet,
                cmd,
                expected,
                timeout_s=self.timeout_s if timeout_s is None else float(timeout_s),
                retries=self.retries if retries is None else max(0, int(retries)),
                counter=self.drops,
            )
        rows = []
        for aid in expected:
            ack = acks.get(aid)
            if ack is None:
                rows.append(CommandResult(aid, "no ack"))
                continue
            latency = (ack.stamp_ns - issued_ns) / 1e6 if ack.stamp_ns else None
            rows.append(
                CommandResult(
                    aid, "acked" if ack.ok else "refused", ack.reason, latency, ack.stamp_ns
                )
            )
        return CommandReport(kind, cmd.cmd_id, issued_ns, t0_ns, tuple(rows))

    def require_acked(self, report: CommandReport) -> CommandReport:
        if not report.ok:
            raise CommandNotAcked(report)
        return report

    # --- lifecycle waits -------------------------------------------------------------------

    def wait_states(
        self,
        ids: Iterable[int],
        wanted: Iterable[str],
        timeout_s: float,
        *,
        since_ns: int = 0,
        on_tick: Callable[[], None] | None = None,
        what: str = "",
    ) -> dict[int, AgentStatus]:
        """Wait until every agent's status (stamped after since_ns) is in `wanted`.

        Raises NotReady at once if an agent reports "error" (with its last_error), or naming
        the late agents and their states on timeout. on_tick runs every poll (e.g. rejoin).
        """
        want = set(wanted)
        pending = set(ids)
        deadline = time.monotonic() + timeout_s
        label = what or "/".join(sorted(want))
        while True:
            latest = self.statuses()
            done = {}
            for aid in pending:
                entry = latest.get(aid)
                if entry is None or entry[0].stamp_ns < since_ns:
                    continue
                status = entry[0]
                if status.state == "error":
                    raise NotReady(
                        f"agent {aid} reports an error while waiting for {label}:"
                        f" {status.last_error or 'no reason given'}"
                    )
                if status.state in want:
                    done[aid] = status
            if set(done) == pending:
                return done
            if self.stop_event.is_set():
                raise NotReady(f"interrupted while waiting for {label}")
            if time.monotonic() >= deadline:
                late = sorted(pending - set(done))
                states = ", ".join(
                    f"{aid} {latest[aid][0].state if aid in latest else 'no status'}"
                    for aid in late
                )
                word = "agent" if len(late) == 1 else "agents"
                raise NotReady(f"{word} {id_list(late)} not {label} after {timeout_s:g} s ({states})")
            if on_tick is not None:
                on_tick()
            self.stop_event.wait(0.05)


# --- rejoin ----------------------------------------------------------------------------------

COMEBACK_SETTLE_S = 1.5  # after a new token: a resumed agent may say "running" a tick or two
ERROR_GRACE_S = 2.0  # an agent in error that knows the mission first gets to recover itself
STATUS_FRESH_S = 2.0  # statuses come at 2 Hz
RETRY_AFTER_S = 3.0


@dataclass
class RejoinTask:
    agent_id: int
    phase: str = "upload"  # [settle ->] upload -> wait_ready -> done | failed
    since_ns: int = 0
    deadline: float = 0.0
    started: float = field(default_factory=time.monotonic)
    why: str = ""  # comeback | waiting_config | error


class Rejoiner:
    """Brings back agents that restart, resume or fail during a mission (on by default;
    --no-rejoin).

    Stage of the mission decides how far a returning agent is taken: "configured" (upload
    only), "airborne" (upload + takeoff), "started" (upload + takeoff + start with the
    mission t0, then hold if the rest of the fleet is holding).

    Triggers: a new liveliness token (the agent's status is awaited up to settle_s, unless it
    asks for a configuration: one that is already running the mission with the same t0 and
    configuration is left alone); a
    scenario agent that still waits for a configuration well after its ack; and, once the
    mission has started, a scenario agent alive and in "error" (its vehicle failed safe). An
    agent in error that reports the mission's t0 and configuration recovers by itself (see
    agent_proc.agent), so it gets error_grace_s first. The upload is skipped when the agent
    already has the mission's configuration.
    """

    def __init__(
        self,
        station: GroundStation,
        configs: dict[int, AgentConfig],
        *,
        enabled: bool = True,
        ready_timeout_s: float = 60.0,
        log: Callable[[str], None] = lambda _line: None,
        settle_s: float = COMEBACK_SETTLE_S,
        error_grace_s: float = ERROR_GRACE_S,
    ) -> None:
        self.station = station
        self.configs = dict(configs)
        self.enabled = enabled
        self.ready_timeout_s = ready_timeout_s
        self.log = log
        self.settle_s = settle_s
        self.error_grace_s = error_grace_s
        self.stage = "none"
        self.t0_ns: int | None = None
        self.tasks: dict[int, RejoinTask] = {}
        self.acked_ns: dict[int, int] = {}
        self.rejoined: dict[int, int] = {}  # agent id -> times it was brought back
        self.events: list[str] = []  # the last 50, oldest first
        self._fresh: list[str] = []
        self._retry_after: dict[int, float] = {}
        self._error_since: dict[int, float] = {}  # monotonic, first "error" status of a streak

    def note_uploaded(self, report: UploadReport) -> None:
        now = self.station.clock.now_ns()
        for row in report.results:
            if row.ok:
                self.acked_ns[row.agent_id] = now

    def _say(self, text: str) -> None:
        self.events.append(text)
        del self.events[:-50]
        self._fresh.append(text)
        self.log(text)

    def drain_events(self) -> list[str]:
        """Events since the previous call (for the monitor)."""
        out, self._fresh = self._fresh, []
        return out

    def in_mission(self, status: AgentStatus) -> bool:
        """Is the agent flying this mission now (same t0, same configuration)?"""
        cfg = self.configs.get(status.agent_id)
        return (
            self.stage == "started"
            and self.t0_ns is not None
            and cfg is not None
            and status.state in IN_MISSION_STATES
            and status.mission_t0_ns == self.t0_ns
            and status.config_id == cfg.config_id
        )

    def step(self) -> None:
        """One non-blocking pass (uploads and command acks take milliseconds)."""
        joined: dict[int, int] = {}
        for ident, is_alive, event_ns in self.station.agents.events():
            try:
                aid = int(ident)
            except ValueError:
                continue
            if aid not in self.configs:
                continue
            if is_alive:
                # Tokens seen before our upload are the initial fleet, not a comeback.
                if event_ns > self.acked_ns.get(aid, event_ns):
                    joined[aid] = event_ns
            else:
                self._say(f"agent {aid} lost (liveliness)")
                self.tasks.pop(aid, None)
                joined.pop(aid, None)
                self._error_since.pop(aid, None)
        if not self.enabled or self.stage == "none":
            return
        statuses = self.station.statuses()
        now_ns = self.station.clock.now_ns()
        for aid, event_ns in joined.items():
            if aid not in self.tasks:
                self._say(f"agent {aid} is back (liveliness): checking its status")
                self.tasks[aid] = RejoinTask(
                    aid, "settle", since_ns=event_ns, deadline=time.monotonic() + self.settle_s,
                    why="comeback",
                )
        # Fallback to liveliness: a scenario agent that still waits for a configuration well
        # after its ack (a restart whose token change we did not see).
        for aid, (status, _recv) in statuses.items():
            if (
                aid in self.configs
                and aid not in self.tasks
                and status.state == "waiting_config"
                and status.stamp_ns > self.acked_ns.get(aid, now_ns) + 2 * NS_PER_S
                and time.monotonic() >= self._retry_after.get(aid, 0.0)
            ):
                self._say(f"agent {aid} waits for a configuration: re-uploading it")
                self.tasks[aid] = RejoinTask(aid, why="waiting_config")
        self._errors_mid_mission(statuses)
        for aid in list(self.tasks):
            self._advance(self.tasks[aid], statuses)

    def _errors_mid_mission(self, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        """Scenario agents alive and in "error" once the mission has started."""
        if self.stage != "started" or self.t0_ns is None:
            return
        alive: set[int] | None = None
        wall_ns = time.time_ns()  # receive times are wall-clock (transport.LatestCache)
        for aid, (status, recv_ns) in statuses.items():
            if aid not in self.configs:
                continue
            if status.state != "error":
                self._error_since.pop(aid, None)
                continue
            if aid in self.tasks or wall_ns - recv_ns > STATUS_FRESH_S * NS_PER_S:
                continue
            now = time.monotonic()
            since = self._error_since.setdefault(aid, now)
            if now < self._retry_after.get(aid, 0.0):
                continue
            knows = (
                status.mission_t0_ns == self.t0_ns
                and status.config_id == self.configs[aid].config_id
            )
            if knows and now - since < self.error_grace_s:
                continue  # it goes back into the mission by itself
            if alive is None:
                alive = self.station.alive_agents()
            if aid not in alive:
                continue  # a comeback will be seen by liveliness
            self._say(
                f"agent {aid} in error mid-mission ({status.last_error or 'no reason given'}):"
                " bringing it back"
            )
            self.tasks[aid] = RejoinTask(aid, since_ns=status.stamp_ns, why="error")

    def _fail(self, task: RejoinTask, why: str) -> None:
        task.phase = "failed"
        self._say(f"rejoin of agent {task.agent_id} failed: {why}")
        self._retry_after[task.agent_id] = time.monotonic() + RETRY_AFTER_S
        self.tasks.pop(task.agent_id, None)

    def _back_by_itself(self, task: RejoinTask, status: AgentStatus) -> None:
        elapsed = time.monotonic() - task.started
        self._finish(
            task,
            f"agent {task.agent_id} rejoined the mission (same t0): already {status.state}"
            f" after {elapsed:.1f} s",
        )

    def _advance(self, task: RejoinTask, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        st = self.station
        aid = task.agent_id
        cfg = self.configs[aid]
        entry = statuses.get(aid)
        status = entry[0] if entry is not None else None
        if status is not None and status.stamp_ns < task.since_ns:
            status = None  # from before the comeback / the failure: says nothing now
        if task.phase == "settle":
            # A new process asks for its configuration at once; any other state may be a
            # resumed agent's last tick before it notices its vehicle: let it settle.
            fresh_start = status is not None and status.state == "waiting_config"
            if time.monotonic() < task.deadline and not fresh_start:
                return
            if status is not None and self.in_mission(status):
                self._back_by_itself(task, status)
                return
            task.phase = "upload"
        if task.phase == "upload":
            note = "it has the configuration"
            if status is None or status.config_id != cfg.config_id:
                report = st.upload({aid: cfg})
                row = report.results[0]
                if not row.ok:
                    self._fail(task, row.sentence())
                    return
                self.note_uploaded(report)
                note = f"{row.round_trip_ms:.1f} ms"
            if self.stage == "configured":
                self._finish(task, f"agent {aid} reconfigured ({note})")
                return
            if status is not None and status.state in IN_MISSION_STATES:
                self._start(task, statuses)  # flying already: a takeoff would be refused
                return
            takeoff = st.command("takeoff", [aid])
            if not takeoff.ok:
                latest = st.statuses().get(aid)
                if latest is not None and self.in_mission(latest[0]):
                    self._back_by_itself(task, latest[0])  # it recovered meanwhile
                    return
                self._fail(task, takeoff.reason())
                return
            task.phase = "wait_ready"
            # Statuses stamped after the agent's ack show what the takeoff did.
            acked = [r.stamp_ns for r in takeoff.results if r.stamp_ns]
            task.since_ns = max([takeoff.issued_ns, *acked])
            task.deadline = time.monotonic() + self.ready_timeout_s
            return
        if task.phase == "wait_ready":
            if status is not None:
                if status.state == "error":
                    self._fail(task, f"agent {aid} error: {status.last_error}")
                    return
                if status.state in AIRBORNE_STATES:
                    self._start(task, statuses)
                    return
            if time.monotonic() > task.deadline:
                state = entry[0].state if entry is not None else "no status"
                self._fail(task, f"not ready after {self.ready_timeout_s:g} s ({state})")

    def _start(self, task: RejoinTask, statuses: dict[int, tuple[AgentStatus, int]]) -> None:
        st = self.station
        aid = task.agent_id
        if self.stage != "started" or self.t0_ns is None:
            self._finish(task, f"agent {aid} reconfigured and airborne")
            return
        start = st.command("start", [aid], t0_ns=self.t0_ns)
        if not start.ok:
            self._fail(task, start.reason())
            return
        # Held by command, not holding for a stale neighbour (the rejoining agent's neighbours
        # hold because of it: a hold inferred from that would keep it held for good).
        others = [s.commanded_hold for a, (s, _) in statuses.items() if a != aid and a in self.configs]
        if others and sum(others) * 2 > len(others):
            hold = st.command("hold", [aid])
            if not hold.ok:
                self._fail(task, hold.reason())
                return
        elapsed = time.monotonic() - task.started
        self._finish(task, f"agent {aid} rejoined the mission (same t0) in {elapsed:.1f} s")

    def _finish(self, task: RejoinTask, text: str) -> None:
        task.phase = "done"
        self.rejoined[task.agent_id] = self.rejoined.get(task.agent_id, 0) + 1
        self.tasks.pop(task.agent_id, None)
        self._error_since.pop(task.agent_id, None)
        self._say(text)

    def busy(self) -> set[int]:
        return set(self.tasks)
