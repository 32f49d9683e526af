"""The ground station's Zenoh side: agents by liveliness, uploads, fleet commands.

`GroundStation` holds one session's worth of ground-station I/O: its own liveliness token
(role "ground"), the watchers of the agents and recorders, the agents' status cache and the
design publisher. Every blocking call takes a timeout and returns a per-agent result table
(results.UploadReport / results.CommandReport); nothing here raises on a refusal except the
`require_*` helpers, which turn a bad table into the matching GroundError.

Agents that come back or fail mid-mission are brought back by ground_station.rejoin.Rejoiner,
which drives a GroundStation.

Threads: Zenoh callbacks only append to queues (transport.Inbox / LatestCache ring channels);
everything is polled from the caller's thread. Uploads to several agents run in a small thread
pool (queries are independent), which keeps one slow agent from delaying the others.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import msgspec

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
from swarm.clock import Clock, WallClock
from swarm.errors import NoAgentError, TransportError
from swarm.messages import AgentConfig, AgentStatus, DesignRecord, FleetCommand
from swarm.net import keys, transport

__all__ = [
    "GroundStation",
    "AIRBORNE_STATES",
    "IN_MISSION_STATES",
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
        session: Any,  # an open zenoh.Session (transport.open_session)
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
        # Everything declared on the session, released in reverse order by close().
        with contextlib.ExitStack() as endpoints:
            keep = endpoints.enter_context
            self._token = keep(transport.declare_alive(session, fleet, "ground", self.ident))
            self.agents = keep(transport.LivelinessWatcher(session, fleet, "agent"))
            self.recorders = keep(transport.LivelinessWatcher(session, fleet, "recorder"))
            self.grounds = keep(transport.LivelinessWatcher(session, fleet, "ground"))
            self._status = keep(
                transport.LatestCache(session, keys.all_agent_status(fleet), AgentStatus, self.drops)
            )
            self._design_pub = keep(transport.ReliablePublisher(session, keys.ground_design(fleet)))
            self._endpoints = endpoints.pop_all()  # constructed: keep them open
        self.design: DesignRecord | None = None
        self.design_published_ns: int | None = None
        self.stop_event = threading.Event()

    @classmethod
    @contextlib.contextmanager
    def open(
        cls, fleet: str, opts: transport.ZenohOptions | None = None, **kwargs: Any
    ) -> Iterator[GroundStation]:
        """Open a session, run a ground station on it, close both (even on error)."""
        with transport.open_session(opts) as session, cls(session, fleet, **kwargs) as station:
            yield station

    def close(self) -> None:
        """Undeclare everything (idempotent)."""
        try:
            self._endpoints.close()
        except Exception:  # a half-closed session must not hide the original error
            pass

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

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
        at_ns: int | None = None,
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
        issued_wall_ns = time.time_ns()  # acks are stamped on the wall clock (lockstep: clock is sim)
        cmd = FleetCommand(
            cmd_id=f"{kind}-{uuid.uuid4().hex[:12]}",
            kind=kind,  # type: ignore[arg-type]  # checked by the FleetCommand literal on encode
            issued_ns=issued_ns,
            t0_ns=t0_ns,
            targets=target_list,
            at_ns=at_ns,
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
            latency = (ack.stamp_ns - issued_wall_ns) / 1e6 if ack.stamp_ns else None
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

