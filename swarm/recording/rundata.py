"""Reading a recorded run: one pass over a run file into RunData (the report and the plot use it).

What is read, from the recording itself:
- the design (shape p*, edges with d_k*, motion, scaling) from the swarm/<fleet>/ground/design
  channel, else from the MCAP metadata "design";
- the ground truth (swarm/<fleet>/plant/truth; t = seconds since t0, null before the start,
  positions in world NED, 2D scenarios in the north-east plane with scenario x = north,
  y = east), stacked into arrays over the mission;
- the agents' control reports (absent in a one-process simulation), decoded partially: only
  the fields the metrics use (ControlHead);
- message counts, missing sequence numbers and undecodable messages (garbage that crossed the
  wire and was recorded as it came) per topic.

The mission is the truth with t >= 0, up to the first stop/land command after the start (when
one is recorded).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import msgspec
import numpy as np

from swarm.errors import WireError
from swarm.messages import (
    AgentState,
    AgentStatus,
    ControlReport,
    DesignRecord,
    FleetCommand,
    FleetEvent,
    PauseWish,
    TruthFrame,
    decode,
)
from swarm.recording.mcap_io import (
    DESIGN_METADATA,
    ReadState,
    SeqGaps,
    iter_records,
    message_type_for_key,
    read_metadata,
)

__all__ = [
    "AgentLoop",
    "ControlHead",
    "RunData",
    "UNDECODABLE",
    "iter_control_heads",
    "load_design",
    "load_run",
]


# The control-report numbers the report keeps in int64 arrays: a bigger one (valid JSON, but
# garbage) makes the message undecodable here instead of an OverflowError in the metrics.
_Int64 = Annotated[int, msgspec.Meta(ge=-(2**63), le=2**63 - 1)]
_StampNs = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]


class _Head(msgspec.Struct):
    seq: int | None = None


class _Nb(msgspec.Struct):
    agent_id: int
    seq: int
    stamp_ns: int


class _Timing(msgspec.Struct):
    period_s: float = 0.0
    jitter_s: float = 0.0
    compute_s: float = 0.0
    data_age_s: float = 0.0
    deadline_missed: bool = False


class ControlHead(msgspec.Struct):
    """What the report reads of a ControlReport (the rest is skipped by the decoder)."""

    agent_id: int
    seq: _Int64
    stamp_ns: _StampNs
    t_s: float | None = None
    neighbours: list[_Nb] = []
    timing: _Timing = msgspec.field(default_factory=_Timing)
    holding: bool = False
    phase: int = 0


_head_dec = msgspec.json.Decoder(_Head)
_control_dec = msgspec.json.Decoder(ControlHead)
# What a decode of a recorded payload raises on garbage (RecursionError: nesting deeper than the
# interpreter's limit, met while skipping the fields the partial decoders do not read).
UNDECODABLE = (WireError, msgspec.DecodeError, msgspec.ValidationError, RecursionError)


@dataclass
class AgentLoop:
    seq: list[int] = field(default_factory=list)
    stamp_ns: list[int] = field(default_factory=list)
    t_s: list[float] = field(default_factory=list)
    period_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    data_age_s: list[float] = field(default_factory=list)
    missed: list[bool] = field(default_factory=list)
    neighbour_age_s: list[float] = field(default_factory=list)


@dataclass
class RunData:
    """What one pass over a run file gathers for the report and the plot."""

    path: str
    design: DesignRecord | None = None
    ids: list[int] = field(default_factory=list)
    truth_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth_stamp_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    truth_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    loops: dict[int, AgentLoop] = field(default_factory=dict)
    # agent -> mission phase -> stamp_ns of its first control tick in that phase
    phase_ticks: dict[int, dict[int, int]] = field(default_factory=dict)
    state_latency_ns: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)
    gaps: SeqGaps = field(default_factory=SeqGaps)
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    t0_ns: int | None = None
    end_ns: int | None = None  # the first stop/land command after the start, if any
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    read_state: ReadState = field(default_factory=ReadState)
    warnings: list[str] = field(default_factory=list)
    pause_wishes: list[PauseWish] = field(default_factory=list)  # the fleet pause (pause_report)
    events: list[FleetEvent] = field(default_factory=list)  # swarm/<fleet>/events, in log order


def _design_from_metadata(meta: dict[str, dict[str, str]]) -> DesignRecord | None:
    record = meta.get(DESIGN_METADATA)
    if not record or "json" not in record:
        return None
    try:
        return decode(record["json"], DesignRecord)
    except WireError:
        return None


def load_design(path: str | Path) -> DesignRecord | None:
    """The last DesignRecord on a ground/design channel, else the metadata "design"."""
    design = None
    for rec in iter_records(path, lambda t: message_type_for_key(t) is DesignRecord):
        try:
            design = decode(rec.data, DesignRecord)
        except WireError:
            continue
    return design if design is not None else _design_from_metadata(read_metadata(path))


def load_run(path: str | Path) -> RunData:
    """One pass over the file (complete or truncated)."""
    run = RunData(path=str(path))
    frames: list[TruthFrame] = []
    for rec in iter_records(path, state=run.read_state):
        topic = rec.topic
        run.counts[topic] = run.counts.get(topic, 0) + 1
        if run.first_log_ns is None or rec.log_time_ns < run.first_log_ns:
            run.first_log_ns = rec.log_time_ns
        if run.last_log_ns is None or rec.log_time_ns > run.last_log_ns:
            run.last_log_ns = rec.log_time_ns
        kind = message_type_for_key(topic)
        try:
            if kind is TruthFrame:
                frames.append(decode(rec.data, TruthFrame))
            elif kind is ControlReport:
                c = _control_dec.decode(rec.data)
                run.gaps.see(topic, c.seq)
                _add_control(run, c)
            elif kind is AgentState:
                run.state_latency_ns.append(rec.log_time_ns - rec.publish_time_ns)
                head = _head_dec.decode(rec.data)
                if head.seq is not None:
                    run.gaps.see(topic, head.seq)
            elif kind is DesignRecord:
                run.design = decode(rec.data, DesignRecord)
            elif kind is FleetCommand:
                cmd = decode(rec.data, FleetCommand)
                if cmd.kind == "start" and cmd.t0_ns is not None:
                    run.t0_ns = cmd.t0_ns
                    run.end_ns = None
                elif cmd.kind in ("stop", "land") and run.t0_ns is not None:
                    end = cmd.at_ns if cmd.at_ns is not None else cmd.issued_ns  # scheduled: at_ns
                    if run.end_ns is None and end > run.t0_ns:
                        run.end_ns = end
            elif kind is PauseWish:
                run.pause_wishes.append(decode(rec.data, PauseWish))
            elif kind is FleetEvent:
                run.events.append(decode(rec.data, FleetEvent))
            elif kind is AgentStatus:
                status = decode(rec.data, AgentStatus)
                if run.t0_ns is None and status.mission_t0_ns is not None:
                    run.t0_ns = status.mission_t0_ns
        except UNDECODABLE:
            run.undecodable[topic] = run.undecodable.get(topic, 0) + 1
    run.metadata = read_metadata(path)
    if run.design is None:
        run.design = _design_from_metadata(run.metadata)
    if run.read_state.truncated:
        run.warnings.append(f"file is truncated ({run.read_state.error}); run `swarm recover`")
    _stack_truth(run, frames)
    return run


def _add_control(run: RunData, c: ControlHead) -> None:
    loop = run.loops.setdefault(c.agent_id, AgentLoop())
    loop.seq.append(c.seq)
    loop.stamp_ns.append(c.stamp_ns)
    loop.t_s.append(math.nan if c.t_s is None else c.t_s)
    loop.period_s.append(c.timing.period_s)
    loop.compute_s.append(c.timing.compute_s)
    loop.data_age_s.append(c.timing.data_age_s)
    loop.missed.append(c.timing.deadline_missed)
    for nb in c.neighbours:
        loop.neighbour_age_s.append((c.stamp_ns - nb.stamp_ns) / 1e9)
    first = run.phase_ticks.setdefault(c.agent_id, {})
    if c.t_s is not None and (c.phase not in first or c.stamp_ns < first[c.phase]):
        first[c.phase] = c.stamp_ns


def _stack_truth(run: RunData, frames: list[TruthFrame]) -> None:
    """The mission part of the truth: 0 <= t, and before the stop/land command if recorded."""
    started = [f for f in frames if f.t is not None and f.t >= 0.0]
    if run.end_ns is not None:
        before = len(started)
        started = [f for f in started if f.stamp_ns <= run.end_ns]
        if len(started) < before:
            run.warnings.append(
                f"{before - len(started)} truth frames after the stop command are not the mission"
            )
    if not started:
        if frames:
            run.warnings.append("truth has no frame after the start (t is null throughout)")
        return
    started.sort(key=lambda f: f.t)
    ids = sorted(v.id for v in started[0].vehicles)
    rows, times, stamps = [], [], []
    skipped = repeated = 0
    for f in started:
        if times and f.t <= times[-1]:
            repeated += 1  # same mission time twice: keep the first (no zero-length steps)
            continue
        by_id = {v.id: v.position for v in f.vehicles}
        if sorted(by_id) != ids:
            skipped += 1
            continue
        rows.append([(list(by_id[i]) + [0.0, 0.0, 0.0])[:3] for i in ids])
        times.append(f.t)
        stamps.append(f.stamp_ns)
    if skipped:
        run.warnings.append(f"{skipped} truth frames with a different vehicle set were skipped")
    if repeated:
        run.warnings.append(f"{repeated} truth frames repeating a mission time were skipped")
    run.ids = ids
    run.truth_t = np.asarray(times, dtype=float)
    run.truth_stamp_ns = np.asarray(stamps, dtype=np.int64)
    run.truth_pos = np.asarray(rows, dtype=float)


def iter_control_heads(path: str | Path) -> Iterator[ControlHead]:
    """The control reports of a run file, partially decoded (undecodable ones are skipped)."""
    for rec in iter_records(path, lambda t: message_type_for_key(t) is ControlReport):
        try:
            yield _control_dec.decode(rec.data)
        except UNDECODABLE:
            continue
