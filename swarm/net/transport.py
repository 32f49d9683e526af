"""The few communication patterns the fleet uses, each wrapped once.

- Sessions: swarm.net.session builds every Zenoh Config and opens sessions (ZenohOptions,
  add_zenoh_args, zenoh_config, open_session); they are re-exported here, so a process needs
  one import for its session and its endpoints.
- State: best effort, drop on congestion, high priority (`StatePublisher`); receivers keep the
  latest value per agent in a RingChannel (`LatestCache`), drained by the control loop, so a slow
  reader never stalls the session.
- Configuration upload: request/reply with timeout (`upload_config` / `serve_config`).
- Fleet commands: published on swarm/<fleet>/cmd, acknowledged per agent on
  swarm/<fleet>/agent/<id>/ack (`send_command` / `CommandListener`), so both are recorded.
- Liveliness: one token per process (`declare_alive`) and a watcher (`LivelinessWatcher`).

Malformed payloads are counted in a DropCounter and dropped, never raised into a callback.
Every wrapper is a context manager (`with StatePublisher(...) as pub:`); close() undeclares
what it declared and is idempotent, so an ExitStack can release a process's endpoints at once.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Generic, Self, TypeVar

import msgspec
import zenoh

from swarm.errors import NoAgentError, TransportError, WireError
from swarm.messages import (
    AgentConfig,
    CommandAck,
    ConfigAck,
    FleetCommand,
    decode,
    encode,
)
from swarm.net import keys
from swarm.net.session import ZenohOptions, add_zenoh_args, open_session, zenoh_config

__all__ = [
    "ZenohOptions",
    "add_zenoh_args",
    "zenoh_config",
    "open_session",
    "DropCounter",
    "StatePublisher",
    "ReliablePublisher",
    "BlockingPublisher",
    "ReplayPublisher",
    "RawSubscriber",
    "LatestCache",
    "FaultInjection",
    "Inbox",
    "serve_config",
    "upload_config",
    "send_command",
    "CommandListener",
    "declare_alive",
    "LivelinessWatcher",
    "wait_alive",
    "AGENT_LEASE_MS",
    "MAX_FUTURE_STAMP_NS",
]

AGENT_LEASE_MS = 1000
# Clock skew tolerated between processes; a state stamped further ahead is dropped and counted.
MAX_FUTURE_STAMP_NS = 1_000_000_000
_T = TypeVar("_T")

class DropCounter:
    """Counts malformed messages by kind; thread-safe (incremented from Zenoh callbacks)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self.last_reason = ""

    def count(self, kind: str, why: str = "") -> None:
        with self._lock:
            self._counts[kind] = self._counts.get(kind, 0) + 1
            self.last_reason = f"{kind}: {why}"[:300]

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


def _payload(sample: zenoh.Sample) -> bytes:
    return sample.payload.to_bytes()


class _Declared:
    """What a wrapper declared on the session: undeclared once by close() or at `with` exit."""

    _declared: tuple[Any, ...] = ()

    def _declare(self, *entities: Any) -> None:
        self._declared = self._declared + entities

    def close(self) -> None:
        declared, self._declared = self._declared, ()
        failed: Exception | None = None
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception as exc:  # zenoh's own error (e.g. the session already closed)
                failed = failed or exc
        if failed is not None:
            raise TransportError(f"{type(self).__name__}: undeclare failed: {failed}") from failed

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class _Publisher(_Declared):
    def __init__(self, session: zenoh.Session, key: str, **qos: Any) -> None:
        self.key = key
        self._pub = session.declare_publisher(key, **qos)
        self._declare(self._pub)

    def put(self, msg: msgspec.Struct) -> None:
        self._pub.put(encode(msg))

    def put_bytes(self, payload: bytes) -> None:
        self._pub.put(payload)


class StatePublisher(_Publisher):
    """Best effort, drop on congestion, high priority: a late state is worse than none."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        super().__init__(
            session,
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            reliability=zenoh.Reliability.BEST_EFFORT,
            express=True,
        )


class ReliablePublisher(_Publisher):
    """Reliable, dropped on congestion (commands, acks, status, design in real time): on a link
    that died without a FIN (out of radio range) a message is dropped after wait_before_drop
    (1 ms). A BLOCK one would block the put, and every router forwarding it, up to
    wait_before_close (5 s) each: a router pushing non-droppable messages to a dead transport
    starves its RX workers (eclipse-zenoh/zenoh#1876, tests/test_router_stall.py). What rides
    here is retried until acked (commands) or repeated every second (statuses)."""

    def __init__(self, session: zenoh.Session, key: str, block: bool = False) -> None:
        super().__init__(
            session,
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA_HIGH,
            reliability=zenoh.Reliability.RELIABLE,
        )


class BlockingPublisher(ReliablePublisher):
    """Reliable, blocks on congestion: lockstep, where nothing may be dropped."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        super().__init__(session, key, block=True)


class ReplayPublisher(_Publisher):
    """Reliable, blocks on congestion, ordinary data priority: a replay delivers everything
    it republishes without competing with a live fleet's commands."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        super().__init__(
            session,
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=zenoh.Priority.DATA,
        )

    @property
    def matched(self) -> bool:
        """Does a subscriber match the key right now?"""
        return bool(self._pub.matching_status.matching)


class RawSubscriber(_Declared):
    """Every PUT on `key_expr` as (key, payload bytes), for tools that keep what crossed the wire
    (the recorder, the live view), so that zenoh's own types stay in this room.

    With `on_put` the callback runs in Zenoh's thread for each sample: it must only hand the
    sample over, never block. Without it the samples wait in Zenoh's FIFO (`capacity` deep) for
    `try_recv()`, which never blocks.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        on_put: Callable[[str, bytes], None] | None = None,
        *,
        capacity: int = 65536,
    ) -> None:
        self.key = key_expr
        if on_put is not None:

            def on_sample(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.PUT:
                    on_put(str(sample.key_expr), sample.payload.to_bytes())

            self._sub = session.declare_subscriber(key_expr, on_sample)
        else:
            self._sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
        self._declare(self._sub)

    def try_recv(self) -> tuple[str, bytes] | None:
        """The next PUT waiting in the FIFO, or None at once when there is none."""
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                return None
            if sample.kind == zenoh.SampleKind.PUT:
                return str(sample.key_expr), sample.payload.to_bytes()


@dataclass(frozen=True)
class FaultInjection:
    """Receive-side fault injection for experiments (`--fault-drop`, `--fault-delay-ms`).

    drop_ratio: fraction of received samples discarded at random (seeded);
    delay_s: each sample becomes visible only delay_s after it was received.
    """

    drop_ratio: float = 0.0
    delay_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_ratio < 1.0:
            raise TransportError(f"fault drop ratio {self.drop_ratio} must be in [0, 1)")
        if not 0.0 <= self.delay_s < 10.0:
            raise TransportError(f"fault delay {self.delay_s} s must be in [0, 10)")

    @property
    def active(self) -> bool:
        return self.drop_ratio > 0.0 or self.delay_s > 0.0


class LatestCache(_Declared, Generic[_T]):
    """Latest decoded message per agent from a RingChannel; poll() drains it (never blocks).

    With a FaultInjection, samples are dropped at random and/or held back by a fixed delay
    before they count as received (the loss and delay experiments of the faults issue).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keyexpr: str,
        msg_type: type[_T],
        counter: DropCounter,
        key_of: Callable[[Any], int] = lambda m: m.agent_id,
        capacity: int = 64,
        on_sample: Callable[[zenoh.Sample], bool] | None = None,
        faults: FaultInjection | None = None,
    ) -> None:
        import random

        self._faults = faults if faults is not None and faults.active else None
        self._rng = random.Random(faults.seed if faults else 0)
        self._delayed: deque[tuple[int, zenoh.Sample]] = deque()
        self.injected_drops = 0
        self._type = msg_type
        self._counter = counter
        self._key_of = key_of
        self._on_sample = on_sample
        self._latest: dict[int, tuple[_T, int]] = {}
        self._sub = session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(capacity))
        self._declare(self._sub)

    def poll(self) -> dict[int, tuple[_T, int]]:
        """Drain what arrived; return {agent id: (message, receive time ns)}."""
        for sample, recv_ns in self._arrivals():
            if self._on_sample is not None and not self._on_sample(sample):
                continue
            try:
                msg = decode(_payload(sample), self._type)
                ident = self._key_of(msg)
                key_id = keys.parse_agent_id(str(sample.key_expr))
                if key_id is not None and key_id != ident:
                    raise WireError(f"{self._type.__name__} for agent {ident} on {sample.key_expr}")
            except WireError as exc:
                self._counter.count(self._type.__name__, str(exc))
                continue
            prev = self._latest.get(ident)
            stamp = getattr(msg, "stamp_ns", None)
            if stamp is not None and stamp > recv_ns + MAX_FUTURE_STAMP_NS:
                # A stamp from the future would pin the cache and steer extrapolation.
                self._counter.count(self._type.__name__, f"stamp {stamp} ns is in the future")
                continue
            if prev is not None and stamp is not None and stamp < getattr(prev[0], "stamp_ns", 0):
                continue  # out of order: keep the newest measurement (a restart keeps stamps rising)
            self._latest[ident] = (msg, recv_ns)
        return self._latest

    def _arrivals(self) -> list[tuple[zenoh.Sample, int]]:
        now = time.time_ns()
        fresh = []
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                break
            fresh.append(sample)
        if self._faults is None:
            return [(smp, now) for smp in fresh]
        for smp in fresh:
            if self._faults.drop_ratio and self._rng.random() < self._faults.drop_ratio:
                self.injected_drops += 1
                continue
            self._delayed.append((now + int(self._faults.delay_s * 1e9), smp))
        due = []
        while self._delayed and self._delayed[0][0] <= now:
            visible_ns, smp = self._delayed.popleft()
            due.append((smp, visible_ns))
        return due

    def forget(self, ident: int) -> None:
        self._latest.pop(ident, None)


class Inbox(_Declared, Generic[_T]):
    """FIFO of decoded messages from a RingChannel, drained by the caller's thread (no callback
    thread: a Python callable given to declare_subscriber costs a Python thread per subscriber).
    A full channel drops the oldest sample (capacity maxlen), never blocking the session."""

    _WAIT_POLL_S = 0.005

    def __init__(
        self,
        session: zenoh.Session,
        keyexpr: str,
        msg_type: type[_T],
        counter: DropCounter,
        maxlen: int = 10_000,
    ) -> None:
        self._type = msg_type
        self._counter = counter
        self._queue: deque[tuple[str, _T]] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(maxlen))
        self._declare(self._sub)

    def _pull(self) -> None:
        """Decode what the channel holds into the queue (malformed payloads are counted)."""
        if not self._declared:
            return
        with self._lock:
            while True:
                sample = self._sub.try_recv()
                if sample is None:
                    return
                try:
                    msg = decode(_payload(sample), self._type)
                except WireError as exc:
                    self._counter.count(self._type.__name__, str(exc))
                    continue
                except Exception as exc:  # a malformed sample never stops the drain
                    self._counter.count(self._type.__name__, repr(exc))
                    continue
                self._queue.append((str(sample.key_expr), msg))

    def drain(self) -> list[tuple[str, _T]]:
        self._pull()
        out = []
        while self._queue:
            out.append(self._queue.popleft())
        return out

    def wait(self, timeout_s: float) -> bool:
        """Block until something arrived or the timeout passed (polls the channel)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._pull()
            if self._queue:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(self._WAIT_POLL_S, left))


def serve_config(
    session: zenoh.Session,
    fleet: str,
    agent_id: int,
    handler: Callable[[bytes], ConfigAck],
) -> zenoh.Queryable:
    """Agent side of the upload. handler validates and returns the ack (it must be quick)."""

    def on_query(query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            ack = handler(payload)
        except Exception as exc:  # a handler bug must still answer, with the reason
            ack = ConfigAck(agent_id=agent_id, config_id=None, ok=False, reason=f"internal: {exc!r}")
        query.reply(keys.agent_config(fleet, agent_id), encode(ack))

    return session.declare_queryable(keys.agent_config(fleet, agent_id), on_query, complete=True)


def upload_config(
    session: zenoh.Session, fleet: str, cfg: AgentConfig, timeout_s: float = 2.0
) -> ConfigAck:
    """Send one agent its configuration and return its ack.

    Raises NoAgentError at once if no agent serves the key, TransportError on timeout or a
    reply that is not a ConfigAck.
    """
    return request_config_bytes(session, fleet, cfg.agent_id, encode(cfg), timeout_s)


def request_config_bytes(
    session: zenoh.Session, fleet: str, agent_id: int, payload: bytes, timeout_s: float = 2.0
) -> ConfigAck:
    """As upload_config, with raw bytes (used to prove that bad uploads are refused)."""
    key = keys.agent_config(fleet, agent_id)
    replies = session.get(
        key,
        payload=payload,
        timeout=timeout_s,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    started = time.monotonic()
    got_any = False
    for reply in replies:
        got_any = True
        if reply.ok is None:
            raise TransportError(f"agent {agent_id}: error reply {reply.err.payload.to_bytes()!r}")
        return decode(reply.ok.payload.to_bytes(), ConfigAck)
    if not got_any and time.monotonic() - started < timeout_s * 0.9:
        raise NoAgentError(f"no agent {agent_id} in fleet {fleet!r} (nothing serves {key})")
    raise TransportError(f"agent {agent_id}: no reply to the configuration upload within {timeout_s} s")


def send_command(
    session: zenoh.Session,
    fleet: str,
    cmd: FleetCommand,
    expect: Iterable[int],
    timeout_s: float = 2.0,
    retries: int = 2,
    counter: DropCounter | None = None,
) -> dict[int, CommandAck]:
    """Broadcast a fleet command and collect one ack per expected agent.

    The same cmd_id is re-sent to the agents still missing after each timeout slice (agents
    deduplicate by cmd_id). Returns the acks received; a missing agent is absent from the dict.
    """
    expected = set(expect)
    counter = counter or DropCounter()
    acks: dict[int, CommandAck] = {}
    with (
        Inbox(session, keys.all_agent_acks(fleet), CommandAck, counter) as inbox,
        ReliablePublisher(session, keys.fleet_cmd(fleet)) as pub,
    ):
        for _attempt in range(retries + 1):
            missing = expected - set(acks)
            if not missing:
                break
            pub.put(cmd)
            deadline = time.monotonic() + timeout_s / (retries + 1)
            while time.monotonic() < deadline and expected - set(acks):
                inbox.wait(0.02)
                for _key, ack in inbox.drain():
                    if ack.cmd_id == cmd.cmd_id and ack.agent_id in expected:
                        acks[ack.agent_id] = ack
        return acks


class CommandListener(_Declared):
    """Agent side of fleet commands: new commands for this agent, deduplicated by cmd_id."""

    def __init__(
        self, session: zenoh.Session, fleet: str, agent_id: int, counter: DropCounter
    ) -> None:
        self.agent_id = agent_id
        self._inbox = Inbox(session, keys.fleet_cmd(fleet), FleetCommand, counter)
        self._declare(self._inbox)
        self._ack_pub = ReliablePublisher(session, keys.agent_ack(fleet, agent_id))
        self._declare(self._ack_pub)
        self._answered: dict[str, CommandAck] = {}

    def drain(self) -> list[FleetCommand]:
        fresh = []
        for _key, cmd in self._inbox.drain():
            if cmd.targets is not None and self.agent_id not in cmd.targets:
                continue
            previous = self._answered.get(cmd.cmd_id)
            if previous is not None:
                self._ack_pub.put(previous)  # a retry: our ack was lost, say it again
                continue
            fresh.append(cmd)
        return fresh

    def ack(self, cmd: FleetCommand, ok: bool, reason: str = "") -> CommandAck:
        ack = CommandAck(
            cmd_id=cmd.cmd_id,
            agent_id=self.agent_id,
            kind=cmd.kind,
            ok=ok,
            reason=reason,
            stamp_ns=time.time_ns(),
        )
        self._answered[cmd.cmd_id] = ack
        if len(self._answered) > 1000:
            self._answered.pop(next(iter(self._answered)))
        self._ack_pub.put(ack)
        return ack

    def wait(self, timeout_s: float) -> bool:
        return self._inbox.wait(timeout_s)


def declare_alive(session: zenoh.Session, fleet: str, role: str, ident: int | str) -> Any:
    """A liveliness token for this process; it disappears when the session dies or closes."""
    return session.liveliness().declare_token(keys.alive(fleet, role, ident))


class LivelinessWatcher(_Declared):
    """Which processes of a role are alive, with timestamped join/leave events (from a
    RingChannel drained by alive()/events(); no callback thread). An event's stamp is when the
    caller saw it, at most one call late."""

    def __init__(self, session: zenoh.Session, fleet: str, role: str) -> None:
        self.role = role
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._events: deque[tuple[str, bool, int]] = deque(maxlen=10_000)
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_role(fleet, role), zenoh.handlers.RingChannel(10_000), history=True
        )
        self._declare(self._sub)

    def _pull(self) -> None:
        if not self._declared:
            return
        while True:
            sample = self._sub.try_recv()
            if sample is None:
                return
            parsed = keys.parse_alive(str(sample.key_expr))
            if parsed is None:
                continue
            ident = parsed[1]
            is_alive = sample.kind == zenoh.SampleKind.PUT
            if is_alive:
                self._alive.add(ident)
            else:
                self._alive.discard(ident)
            self._events.append((ident, is_alive, time.time_ns()))

    def alive(self) -> set[str]:
        with self._lock:
            self._pull()
            return set(self._alive)

    def events(self) -> list[tuple[str, bool, int]]:
        with self._lock:
            self._pull()
            out = list(self._events)
            self._events.clear()
            return out


def wait_alive(
    session: zenoh.Session,
    fleet: str,
    role: str,
    ids: set[str] | None,
    timeout_s: float,
    check: Callable[[], None] = lambda: None,
    *,
    poll_s: float = 0.05,
) -> None:
    """Block until the liveliness tokens of `ids` of `role` are all up (None: any one of them).

    `check` runs between polls and may raise to end the wait (a child process died, the user
    interrupted). After timeout_s a TransportError names the missing ids (the first ten).
    """
    with LivelinessWatcher(session, fleet, role) as watcher:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            up = watcher.alive()
            if (ids is None and up) or (ids is not None and ids <= up):
                return
            check()
            time.sleep(poll_s)
        up = watcher.alive()
    missing = sorted((ids or {"?"}) - up, key=lambda x: (len(x), x))
    more = " ..." if len(missing) > 10 else ""
    raise TransportError(
        f"{role}: {len(missing)} not alive after {timeout_s:g} s"
        f" ({len(up)} up; missing {', '.join(missing[:10])}{more})"
    )
