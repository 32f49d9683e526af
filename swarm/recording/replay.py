"""A recorded run back onto Zenoh, or (verify) re-simulated offline; `swarm replay` is its CLI.

Replay republishes the recorded payloads, unchanged, in recording order at their original
timing (log time, divided by --speed), so the live monitor or any subscriber sees the run again.
--fleet NEW rewrites the fleet chunk of every key (swarm/<old>/... -> swarm/NEW/...); payloads
are not touched (they are what crossed the wire). The Foxglove extras (viz/ keys) are not
republished unless --include-viz. Replay waits (--wait) for a subscriber to match before it
starts, so a listener that is already up gets every sample; all samples go reliable/blocking.

--verify recomputes every recorded control tick of a running agent with the agents' own pure
step (swarm.formation.control.replay_command -> compute_command) from the recorded inputs: the own and
neighbour states the report names by (agent, seq, stamp) on agent/*/state, the configuration
on agent/<id>/config/active with the report's config_id, and the mission epoch t0 from the
recorded start command or the agent's status. It prints, per agent, the largest difference
from the recorded command and exits non-zero on a mismatch or on missing inputs (named).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import msgspec
import numpy as np

from swarm.clock import Clock, WallClock
from swarm.errors import RecordingError, SwarmError, WireError
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    ControlReport,
    FleetCommand,
    NeighbourInput,
    decode,
)
from swarm.net import keys
from swarm.recording.mcap_io import (
    fleet_of_topic,
    iter_records,
    message_type_for_key,
    rewrite_fleet,
    summarize,
    topic_matches,
)

__all__ = [
    "ReplayResult",
    "replay",
    "Progress",
    "AgentVerdict",
    "VerifyResult",
    "verify",
    "VIZ_PATTERN",
]

VIZ_PATTERN = keys.viz_any_fleet()


@dataclass
class ReplayResult:
    published: int = 0
    topics: int = 0
    span_s: float = 0.0
    wall_s: float = 0.0
    max_lag_s: float = 0.0
    matched: bool = False


class Progress:
    """A progress bar on a TTY (redrawn in place), plain lines every 10 % otherwise."""

    def __init__(self, total: int, stream: TextIO | None = None, label: str = "replay") -> None:
        self.total = max(total, 1)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self._last_draw = 0.0
        self._last_decile = -1

    def update(self, done: int, t_s: float, span_s: float) -> None:
        frac = min(done / self.total, 1.0)
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw < 0.1 and done < self.total:
                return
            self._last_draw = now
            bar = "#" * int(frac * 30)
            self.stream.write(
                f"\r{self.label} [{bar:<30}] {frac * 100:5.1f}% {done}/{self.total}"
                f"  t {t_s:7.2f}/{span_s:.2f} s"
            )
            self.stream.flush()
            return
        decile = int(frac * 10)
        if decile > self._last_decile:
            self._last_decile = decile
            self.stream.write(
                f"{self.label}: {frac * 100:.0f}% ({done}/{self.total} messages,"
                f" t {t_s:.2f}/{span_s:.2f} s)\n"
            )
            self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _selector(topics: Iterable[str] | None, include_viz: bool) -> Callable[[str], bool]:
    patterns = list(topics) if topics else None

    def accept(topic: str) -> bool:
        if not include_viz and topic_matches(topic, [VIZ_PATTERN]):
            return False
        return patterns is None or topic in patterns or topic_matches(topic, patterns)

    return accept


def replay(
    session: Any,
    path: str | Path,
    *,
    speed: float = 1.0,
    topics: Iterable[str] | None = None,
    fleet: str | None = None,
    include_viz: bool = False,
    wait_s: float = 3.0,
    clock: Clock | None = None,
    progress: Progress | None = None,
    stop: threading.Event | None = None,
) -> ReplayResult:
    """Republish a recording onto an open Zenoh session (blocks until done or stop is set).

    topics: exact topics or key expressions (in the recording's own fleet); fleet: rewrite
    the fleet chunk of every key; wait_s: how long to wait for a matching subscriber first.
    """
    from swarm.net.transport import ReplayPublisher  # here: --verify needs no zenoh

    if speed <= 0:
        raise RecordingError(f"--speed {speed}: must be > 0")
    if fleet is not None:
        keys.validate_fleet(fleet)
    clock = clock or WallClock()
    accept = _selector(topics, include_viz)
    info = summarize(path)
    selected = {t: c for t, c in info.channels.items() if accept(t)}
    total = sum(c.count for c in selected.values())
    result = ReplayResult(topics=len(selected), span_s=info.span_s)
    publishers: dict[str, Any] = {}
    try:
        for topic in selected:
            key = rewrite_fleet(topic, fleet) if fleet else topic
            # Reliable and blocking for every key (live, states are best effort): a replay
            # is for seeing everything that was recorded.
            publishers[topic] = ReplayPublisher(session, key)
        deadline = time.monotonic() + wait_s
        while publishers and time.monotonic() < deadline:
            if any(p.matched for p in publishers.values()):
                result.matched = True
                break
            time.sleep(0.02)
        if progress is None:
            progress = Progress(total)
        first_log: int | None = None
        start_ns = clock.now_ns()
        wall0 = time.monotonic()
        for rec in iter_records(path, lambda t: t in selected):
            if stop is not None and stop.is_set():
                break
            if first_log is None:
                first_log = rec.log_time_ns
            target = start_ns + int((rec.log_time_ns - first_log) / speed)
            now = clock.now_ns()
            if target > now:
                clock.sleep_until_ns(target)
            else:
                result.max_lag_s = max(result.max_lag_s, (now - target) / 1e9)
            publishers[rec.topic].put_bytes(rec.data)
            result.published += 1
            progress.update(result.published, (rec.log_time_ns - first_log) / 1e9, info.span_s)
        progress.close()
        result.wall_s = time.monotonic() - wall0
        # Let the last reliable samples leave before the publishers go away.
        time.sleep(0.3)
    finally:
        for pub in publishers.values():
            pub.close()
    return result


# --- verify ---------------------------------------------------------------------------------


class _Head(msgspec.Struct):
    seq: int | None = None
    stamp_ns: int | None = None


_head_dec = msgspec.json.Decoder(_Head)


@dataclass
class AgentVerdict:
    agent_id: int
    ticks: int = 0
    before_start: int = 0
    max_diff_m_s: float = 0.0
    mismatches: int = 0
    holding_mismatches: int = 0
    unverifiable: int = 0  # ticks whose inputs were not all recorded
    missing: list[str] = field(default_factory=list)
    first_mismatch: str = ""

    def note_missing(self, what: str) -> None:
        if len(self.missing) < 100:
            self.missing.append(what)

    def missing_ratio(self) -> float:
        total = self.ticks + self.unverifiable
        return self.unverifiable / total if total else 1.0

    def ok(self, max_missing_ratio: float = 0.0) -> bool:
        if self.mismatches or self.ticks == 0:
            return False
        return self.missing_ratio() <= max_missing_ratio if self.unverifiable else not self.missing

    def text(self, tolerance: float, max_missing_ratio: float = 0.0) -> str:
        status = "ok" if self.ok(max_missing_ratio) else "FAIL"
        line = (
            f"agent {self.agent_id}: {self.ticks} ticks re-simulated, max |diff|"
            f" {self.max_diff_m_s:.3g} m/s (tolerance {tolerance:g}), {self.mismatches}"
            f" mismatches, {self.unverifiable} ticks with missing inputs -> {status}"
        )
        if self.ticks == 0 and not self.missing:
            line += " (no running control tick recorded)"
        if self.first_mismatch:
            line += f"\n  first mismatch: {self.first_mismatch}"
        for what in self.missing[:10]:
            line += f"\n  missing: {what}"
        if len(self.missing) > 10:
            line += f"\n  ... and more missing inputs ({self.unverifiable} ticks in all)"
        return line


@dataclass
class VerifyResult:
    tolerance: float
    max_missing_ratio: float = 0.0
    agents: dict[int, AgentVerdict] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        limit = self.max_missing_ratio
        return bool(self.agents) and all(v.ok(limit) for v in self.agents.values())

    def text(self) -> str:
        if not self.agents:
            return "verify: no control reports in the recording -> FAIL"
        lines = [
            v.text(self.tolerance, self.max_missing_ratio) for _, v in sorted(self.agents.items())
        ]
        lines.append("verify: " + ("PASS" if self.ok else "FAIL"))
        return "\n".join(lines)


def verify(
    path: str | Path, tolerance: float = 1e-9, *, max_missing_ratio: float = 0.0
) -> VerifyResult:
    """Re-simulate every running control tick from its recorded inputs (two passes).

    A tick whose inputs (states, configuration, t0) are not all in the recording cannot be
    re-simulated: it is named, and counted against max_missing_ratio (default 0: any missing
    input fails; live states are best effort, so a real recording may lack a few).
    """
    from swarm.formation.control import replay_command

    states: dict[tuple[int, int, int], bytes] = {}
    configs: dict[int, dict[int, AgentConfig]] = {}
    t0s: dict[int, set[int]] = {}
    fleet_t0s: set[int] = set()
    result = VerifyResult(tolerance=tolerance, max_missing_ratio=max_missing_ratio)
    bad_inputs: list[str] = []
    for rec in iter_records(path):
        kind = message_type_for_key(rec.topic)
        if kind is AgentState:
            ident = keys.parse_agent_id(rec.topic)
            try:
                head = _head_dec.decode(rec.data)
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                # RecursionError: garbage nested deeper than the interpreter's limit
                bad_inputs.append(f"undecodable state on {rec.topic}")
                continue
            if ident is not None and head.seq is not None and head.stamp_ns is not None:
                states[(ident, head.seq, head.stamp_ns)] = rec.data
        elif kind is AgentConfig:
            try:
                cfg = decode(rec.data, AgentConfig)
            except WireError as exc:
                bad_inputs.append(f"{rec.topic}: {exc}")
                continue
            configs.setdefault(cfg.agent_id, {})[cfg.config_id] = cfg
        elif kind is AgentStatus:
            try:
                status = decode(rec.data, AgentStatus)
            except WireError:
                continue
            if status.mission_t0_ns is not None:
                t0s.setdefault(status.agent_id, set()).add(status.mission_t0_ns)
        elif kind is FleetCommand:
            try:
                cmd = decode(rec.data, FleetCommand)
            except WireError:
                continue
            if cmd.kind == "start" and cmd.t0_ns is not None:
                if cmd.targets is None:
                    fleet_t0s.add(cmd.t0_ns)
                else:
                    for ident in cmd.targets:
                        t0s.setdefault(ident, set()).add(cmd.t0_ns)

    decoded: dict[tuple[int, int, int], AgentState] = {}

    def find_state(ref: NeighbourInput) -> AgentState | None:
        k = (ref.agent_id, ref.seq, ref.stamp_ns)
        state = decoded.get(k)
        if state is None and k in states:
            state = decoded[k] = decode(states[k], AgentState)
        return state

    last_law: dict[int, list[float]] = {}  # per agent: its last command of the law (what a coast flies)
    for rec in iter_records(path, lambda t: message_type_for_key(t) is ControlReport):
        try:
            report = decode(rec.data, ControlReport)
        except WireError as exc:
            ident = keys.parse_agent_id(rec.topic) or 0
            verdict = result.agents.setdefault(ident, AgentVerdict(ident))
            verdict.note_missing(f"undecodable control report on {rec.topic}: {exc}")
            verdict.unverifiable += 1
            continue
        verdict = result.agents.setdefault(report.agent_id, AgentVerdict(report.agent_id))
        if report.t_s is None:
            verdict.before_start += 1
            continue
        # A coast (fleet pause) flies the agent's last command of the law: check that it is.
        coast_differs = report.coast_body_m_s is not None and report.coast_body_m_s != last_law.get(report.agent_id)
        if not report.holding:
            last_law[report.agent_id] = list(report.command_body_m_s)
        elif report.coast_body_m_s is None:
            last_law.pop(report.agent_id, None)
        where = f"tick seq {report.seq}"
        fleet_of = fleet_of_topic(rec.topic) or "fleet"
        cfg = configs.get(report.agent_id, {}).get(report.config_id)
        if cfg is None:
            verdict.unverifiable += 1
            verdict.note_missing(
                f"{where}: configuration {report.config_id} of agent {report.agent_id} is not"
                f" recorded (on {keys.agent_config_active(fleet_of, report.agent_id)})"
            )
            continue
        candidates = t0s.get(report.agent_id, set()) | fleet_t0s
        if not candidates:
            verdict.unverifiable += 1
            verdict.note_missing(
                f"{where}: no mission t0 recorded for agent {report.agent_id}"
                " (start command on cmd or mission_t0_ns in its status)"
            )
            continue
        implied = report.stamp_ns - report.t_s * 1e9
        t0 = min(candidates, key=lambda c: abs(c - implied))
        if report.mission_t0_ns is not None:
            t0 = report.mission_t0_ns  # t0 plus the fleet pauses before this tick
        lost = [
            ref
            for ref in [report.own_state, *report.neighbours]
            if (ref.agent_id, ref.seq, ref.stamp_ns) not in states
        ]
        if lost:
            verdict.unverifiable += 1
            for ref in lost:
                verdict.note_missing(
                    f"{where}: state seq {ref.seq} of agent {ref.agent_id} (stamp"
                    f" {ref.stamp_ns}) is not recorded"
                )
            continue
        try:
            out = replay_command(cfg, report, find_state, t0)
        except SwarmError as exc:
            verdict.unverifiable += 1
            verdict.note_missing(f"{where}: {exc}")
            continue
        verdict.ticks += 1
        recorded = np.asarray(report.command_body_m_s, dtype=float)
        recomputed = np.asarray(out.command_body_m_s, dtype=float)
        if recorded.shape != recomputed.shape:
            diff = float("inf")
        else:
            diff = float(np.max(np.abs(recorded - recomputed))) if recorded.size else 0.0
        verdict.max_diff_m_s = max(verdict.max_diff_m_s, diff)
        hold_differs = bool(out.holding) != bool(report.holding)
        if hold_differs:
            verdict.holding_mismatches += 1
        if coast_differs:
            verdict.mismatches += 1
            if not verdict.first_mismatch:
                verdict.first_mismatch = f"{where} (t = {report.t_s:.3f} s): coasts with {report.coast_body_m_s}, not the last command of the law"
        elif diff > tolerance or hold_differs:
            verdict.mismatches += 1
            if not verdict.first_mismatch:
                verdict.first_mismatch = (
                    f"{where} (t = {report.t_s:.3f} s): recorded {list(recorded)}, recomputed"
                    f" {list(recomputed)}" + (" (holding differs)" if hold_differs else "")
                )
    if bad_inputs:
        for verdict in result.agents.values():
            for what in bad_inputs[:5]:
                verdict.note_missing(what)
    return result

