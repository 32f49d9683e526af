"""MCAP files of a run: one writer (RunWriter) and tolerant readers.

Layout of a run file:
- one channel per Zenoh key expression (the topic is the key, e.g. swarm/f1/agent/3/state);
- schema encoding "jsonschema" (msgspec's schema of the message Struct, named "swarm.<Type>"),
  message encoding "json", payload bytes exactly as they crossed the wire;
- the Foxglove extras (swarm/<fleet>/viz/...) are the foxglove-sdk's typed messages: schema and
  message encoding "protobuf", the SDK's schema by its exact name (e.g. foxglove.SceneUpdate).
  Logs written before the SDK carry those channels as JSON with the JSON schemas; the readers
  take either, and nothing but a Foxglove viewer reads the viz channels;
- zstd chunks, closed at least every `chunk_flush_s` seconds (wall time), so a writer killed
  with SIGKILL loses at most about that much: every closed chunk is readable afterwards;
- metadata records: "design" (written automatically with every DesignRecord, {"json": ...};
  a payload on the design key that does not decode as one is written, not made metadata),
  "scenario" ({"toml": ..., "path": ...}) and whatever the writer's user adds.

The readers walk the file front to back (no summary needed), so they work on complete files and
on files whose writer was killed: they stop quietly at the first incomplete record. A killed
file is made valid again with `swarm recover` (swarm/recover.py).
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from swarm.errors import RecordingError, WireError
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    ClockSample,
    CommandAck,
    ControlReport,
    DesignRecord,
    FleetCommand,
    FleetEvent,
    PauseWish,
    TruthFrame,
    decode,
    encode,
    json_schema,
)
from swarm.net import keys

__all__ = [
    "RunWriter",
    "Record",
    "ReadState",
    "ChannelInfo",
    "FileSummary",
    "message_type_for_key",
    "schema_for_key",
    "ChannelFormat",
    "channel_format",
    "topic_matches",
    "iter_messages",
    "iter_records",
    "raw_records",
    "read_metadata",
    "read_channels",
    "summarize",
    "rewrite_fleet",
    "SeqGaps",
    "fleet_of_topic",
    "SCHEMA_ENCODING",
    "MESSAGE_ENCODING",
    "DESIGN_METADATA",
    "SCENARIO_METADATA",
]

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
DESIGN_METADATA = "design"
SCENARIO_METADATA = "scenario"
_PROFILE = ""  # no MCAP well-known profile fits JSON over Zenoh
_LIBRARY = "swarm-scaling mcap_io"
# A record longer than this in a truncated file is a garbage length, not data.
_RECORD_SIZE_LIMIT = 1 << 30

# The key suffixes, derived from swarm.net.keys (the one place keys are built) with placeholders.
_F, _ID = "F", 1
_AGENT_PREFIX = keys.agent_state(_F, _ID).rsplit("/", 1)[0] + "/"
_FLEET_PREFIX = keys.fleet_root(_F) + "/"
_AGENT_TYPES: dict[str, type] = {
    keys.agent_state(_F, _ID).removeprefix(_AGENT_PREFIX): AgentState,
    keys.agent_control(_F, _ID).removeprefix(_AGENT_PREFIX): ControlReport,
    keys.agent_status(_F, _ID).removeprefix(_AGENT_PREFIX): AgentStatus,
    keys.agent_ack(_F, _ID).removeprefix(_AGENT_PREFIX): CommandAck,
    keys.agent_pause(_F, _ID).removeprefix(_AGENT_PREFIX): PauseWish,
    keys.agent_config_active(_F, _ID).removeprefix(_AGENT_PREFIX): AgentConfig,
}
_FLEET_TYPES: dict[str, type] = {
    keys.fleet_cmd(_F).removeprefix(_FLEET_PREFIX): FleetCommand,
    keys.ground_design(_F).removeprefix(_FLEET_PREFIX): DesignRecord,
    keys.plant_truth(_F).removeprefix(_FLEET_PREFIX): TruthFrame,
    keys.sim_clock(_F).removeprefix(_FLEET_PREFIX): ClockSample,
    keys.fleet_events(_F).removeprefix(_FLEET_PREFIX): FleetEvent,
}
_FOXGLOVE_SCHEMAS: dict[str, str] = {
    keys.viz_scene(_F).removeprefix(_FLEET_PREFIX): "foxglove.SceneUpdate",
    keys.viz_poses(_F).removeprefix(_FLEET_PREFIX): "foxglove.PosesInFrame",
}
_DESIGN_SUFFIX = keys.ground_design(_F).removeprefix(_FLEET_PREFIX)
_AGENT_CHUNK = _AGENT_PREFIX.removeprefix(_FLEET_PREFIX).split("/")[0]  # "agent"


def _split(key: str) -> tuple[str, str] | None:
    """(fleet, rest after swarm/<fleet>/) or None for a key outside the layout."""
    root = keys.fleet_root(_F).split("/")[0]
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != root or not parts[1]:
        return None
    return parts[1], parts[2]


def fleet_of_topic(topic: str) -> str | None:
    """The fleet name in swarm/<fleet>/..., or None."""
    split = _split(topic)
    return split[0] if split else None


def rewrite_fleet(topic: str, fleet: str) -> str:
    """The same key in another fleet (replay --fleet)."""
    split = _split(topic)
    if split is None:
        raise RecordingError(f"topic {topic!r} is not a swarm/<fleet>/... key")
    return f"{keys.fleet_root(fleet)}/{split[1]}"


def message_type_for_key(key: str) -> type | None:
    """The message Struct carried on a key expression, or None (unknown key, Foxglove extras)."""
    split = _split(key)
    if split is None:
        return None
    rest = split[1]
    parts = rest.split("/", 2)
    if parts[0] == _AGENT_CHUNK and len(parts) == 3:
        return _AGENT_TYPES.get(parts[2])
    return _FLEET_TYPES.get(rest)


def _foxglove_name_for_key(key: str) -> str | None:
    split = _split(key)
    return _FOXGLOVE_SCHEMAS.get(split[1]) if split else None


@dataclass(frozen=True)
class ChannelFormat:
    """How a channel is written: its schema (name, encoding, data) and message encoding."""

    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def channel_format(key: str, schema_type: type | None = None) -> ChannelFormat:
    """The format of a channel.

    Known message keys get their Struct's JSON schema, the viz keys the foxglove-sdk's protobuf
    schema; an unknown key gets the empty JSON schema (any JSON), so every channel has one.
    """
    kind = schema_type or message_type_for_key(key)
    if kind is not None:
        data = json.dumps(json_schema(kind)).encode()
        return ChannelFormat(f"swarm.{kind.__name__}", SCHEMA_ENCODING, data, MESSAGE_ENCODING)
    fox = _foxglove_name_for_key(key)
    if fox is not None:
        from swarm.recording.foxglove import SDK_TYPES

        schema = SDK_TYPES[fox].get_schema()
        return ChannelFormat(schema.name, schema.encoding, bytes(schema.data), schema.encoding)
    data = b'{"description": "JSON of a key outside the swarm layout"}'
    return ChannelFormat("swarm.Untyped", SCHEMA_ENCODING, data, MESSAGE_ENCODING)


def schema_for_key(key: str, schema_type: type | None = None) -> tuple[str, bytes]:
    """(schema name, schema bytes) of a channel (see channel_format)."""
    fmt = channel_format(key, schema_type)
    return fmt.schema_name, fmt.schema_data


def topic_matches(topic: str, patterns: Iterable[str]) -> bool:
    """Key-expression match: '*' is one chunk, '**' any number of chunks (also none)."""
    parts = topic.split("/")
    return any(_chunks_match(parts, p.split("/")) for p in patterns)


def _chunks_match(topic: list[str], pattern: list[str]) -> bool:
    if not pattern:
        return not topic
    head = pattern[0]
    if head == "**":
        return any(_chunks_match(topic[i:], pattern[1:]) for i in range(len(topic) + 1))
    if not topic:
        return False
    if head == "*" or head == topic[0]:
        return _chunks_match(topic[1:], pattern[1:])
    return False


def _is_design(payload: bytes) -> bool:
    """True if the payload decodes as a DesignRecord (so it is valid UTF-8 JSON too)."""
    try:
        decode(payload, DesignRecord)
    except WireError:
        return False
    return True


class RunWriter:
    """Writes a run to MCAP: one channel per key, per-channel sequence numbers, zstd chunks.

    Use as a context manager (close() finishes the file: summary, indexes). Thread-safe.
    `chunk_flush_s` bounds what a killed writer loses: the open chunk is closed and written out
    when that much wall time has passed since the last one (call tick() when idle).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_flush_s: float = 1.0,
        chunk_size: int = 1 << 20,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        self.path = Path(path)
        self.chunk_flush_s = float(chunk_flush_s)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot create {self.path}: {exc}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile=_PROFILE, library=_LIBRARY)
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._design_channels: set[int] = set()
        self.counts: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _channel(self, key: str, schema_type: type | None) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        fmt = channel_format(key, schema_type)
        sid = self._schemas.get(fmt.schema_name)
        if sid is None:
            sid = self._schemas[fmt.schema_name] = self._writer.register_schema(
                name=fmt.schema_name, encoding=fmt.schema_encoding, data=fmt.schema_data
            )
        cid = self._channels[key] = self._writer.register_channel(
            topic=key, message_encoding=fmt.message_encoding, schema_id=sid
        )
        self._seq[cid] = 0
        split = _split(key)
        if split is not None and split[1] == _DESIGN_SUFFIX:
            self._design_channels.add(cid)
        return cid

    def write(
        self,
        key: str,
        msg: msgspec.Struct | bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        schema_type: type | None = None,
    ) -> None:
        """Append one message. Bytes are written as they are; a Struct is JSON encoded.

        log_time_ns is the receive (or simulation) time, publish_time_ns the message's own
        stamp (default: log_time_ns). A DesignRecord on ground/design also becomes the
        metadata record "design"; any other payload there (garbage) is only written.
        """
        if isinstance(msg, msgspec.Struct):
            try:
                payload = encode(msg)
            except TypeError as exc:  # e.g. a numpy float where a float belongs
                raise RecordingError(f"{key}: cannot encode {type(msg).__name__}: {exc}") from None
            schema_type = schema_type or type(msg)
        elif isinstance(msg, bytes | bytearray | memoryview):
            payload = bytes(msg)
        else:
            raise RecordingError(f"{key}: cannot record a {type(msg).__name__}")
        publish = log_time_ns if publish_time_ns is None else publish_time_ns
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path}: write on {key} after close")
            cid = self._channel(key, schema_type)
            seq = self._seq[cid]
            self._seq[cid] = seq + 1
            self._writer.add_message(
                channel_id=cid,
                log_time=int(log_time_ns),
                data=payload,
                publish_time=int(publish),
                sequence=seq & 0xFFFFFFFF,
            )
            self.counts[key] = self.counts.get(key, 0) + 1
            if cid in self._design_channels and _is_design(payload):
                self._metadata_locked(DESIGN_METADATA, {"json": payload.decode(), "topic": key})
            self._maybe_flush_locked()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string values only, as MCAP requires)."""
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise RecordingError(f"metadata {name!r}: values of {bad} are not strings")
        with self._lock:
            self._metadata_locked(name, data)

    def _metadata_locked(self, name: str, data: dict[str, str]) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: metadata {name!r} after close")
        self._writer.add_metadata(name, dict(data))
        # Metadata records go straight to the stream; push them out so a kill keeps them.
        self._file.flush()

    def tick(self) -> None:
        """Close the open chunk if chunk_flush_s has passed (call when idle)."""
        with self._lock:
            if not self._closed:
                self._maybe_flush_locked()

    def flush(self) -> None:
        """Close the open chunk now and push it to the OS."""
        with self._lock:
            if not self._closed:
                self._writer.flush()
                self._last_flush = time.monotonic()

    def _maybe_flush_locked(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.chunk_flush_s:
            self._writer.flush()
            self._last_flush = now

    @property
    def message_count(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def close(self) -> None:
        """Finish the file (summary and indexes) and close it. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()


# --- reading --------------------------------------------------------------------------------


@dataclass
class ReadState:
    """What a front-to-back read met: truncated is True when it stopped at a broken record."""

    truncated: bool = False
    complete: bool = False  # the footer was read
    error: str = ""


_READ_ERRORS = (McapError, struct.error, zstandard.ZstdError, ValueError, EOFError, OSError)


def raw_records(path: str | Path, state: ReadState, validate_crcs: bool = True) -> Iterator[Any]:
    """Every record in file order (chunks opened); stops quietly at the first broken one."""
    from mcap.records import Footer

    try:
        stream = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"cannot open {path}: {exc}") from None
    with stream:
        head = stream.read(len(MCAP0_MAGIC))
        if head != MCAP0_MAGIC[: len(head)]:
            raise RecordingError(f"{path} is not an MCAP file (magic {head!r})")
        if len(head) < len(MCAP0_MAGIC):
            state.truncated = True  # killed before the header made it to disk
            state.error = f"{len(head)} bytes"
            return
        if head != MCAP0_MAGIC:
            raise RecordingError(f"{path} is not an MCAP file (magic {head!r})")
        stream.seek(0)
        reader = StreamReader(
            stream, validate_crcs=validate_crcs, record_size_limit=_RECORD_SIZE_LIMIT
        )
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except _READ_ERRORS as exc:
                state.truncated = True
                state.error = f"{type(exc).__name__}: {exc}"
                return
            if isinstance(record, Footer):
                state.complete = True
            yield record


class Record(msgspec.Struct, frozen=True):
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    sequence: int
    schema_name: str


def iter_records(
    path: str | Path,
    topics: Iterable[str] | Callable[[str], bool] | None = None,
    state: ReadState | None = None,
) -> Iterator[Record]:
    """Messages in file order with their schema name and sequence (see iter_messages)."""
    state = state if state is not None else ReadState()
    accept = _topic_filter(topics)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    wanted: dict[int, bool] = {}
    for record in raw_records(path, state):
        if isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None or not wanted[record.channel_id]:
                continue
            schema = schemas.get(channel.schema_id)
            yield Record(
                topic=channel.topic,
                log_time_ns=record.log_time,
                publish_time_ns=record.publish_time,
                data=record.data,
                sequence=record.sequence,
                schema_name=schema.name if schema is not None else "",
            )
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
            wanted[record.id] = accept(record.topic)


def _topic_filter(topics: Iterable[str] | Callable[[str], bool] | None) -> Callable[[str], bool]:
    if topics is None:
        return lambda _t: True
    if callable(topics):
        return topics
    if isinstance(topics, str):
        topics = [topics]
    exact = {t for t in topics if "*" not in t}
    patterns = [t for t in topics if "*" in t]
    return lambda t: t in exact or (bool(patterns) and topic_matches(t, patterns))


def iter_messages(
    path: str | Path,
    topics: Iterable[str] | Callable[[str], bool] | None = None,
    state: ReadState | None = None,
) -> Iterator[tuple[str, int, int, bytes]]:
    """(topic, log_time_ns, publish_time_ns, payload) in file (= recording) order.

    topics: exact topics and/or key expressions with '*'/'**', or a predicate; None = all.
    Works on complete and on truncated files (stops after the last complete chunk; pass a
    ReadState to learn whether that happened).
    """
    for rec in iter_records(path, topics, state):
        yield rec.topic, rec.log_time_ns, rec.publish_time_ns, rec.data


def read_metadata(path: str | Path, state: ReadState | None = None) -> dict[str, dict[str, str]]:
    """Every metadata record by name (the last one wins on a repeated name)."""
    state = state if state is not None else ReadState()
    out: dict[str, dict[str, str]] = {}
    for record in raw_records(path, state, validate_crcs=False):
        if isinstance(record, Metadata):
            out[record.name] = dict(record.metadata)
    return out


@dataclass
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    count: int = 0


@dataclass
class FileSummary:
    messages: int = 0
    start_ns: int | None = None
    end_ns: int | None = None
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    state: ReadState = field(default_factory=ReadState)

    @property
    def span_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def summarize(path: str | Path) -> FileSummary:
    """One pass over the file: channels with schemas and counts, time span, metadata."""
    out = FileSummary()
    schemas: dict[int, Schema] = {}
    by_id: dict[int, ChannelInfo] = {}
    for record in raw_records(path, out.state):
        if isinstance(record, Message):
            info = by_id.get(record.channel_id)
            if info is None:
                continue
            info.count += 1
            out.messages += 1
            t = record.log_time
            out.start_ns = t if out.start_ns is None else min(out.start_ns, t)
            out.end_ns = t if out.end_ns is None else max(out.end_ns, t)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel) and record.id not in by_id:
            schema = schemas.get(record.schema_id)
            info = ChannelInfo(
                topic=record.topic,
                schema_name=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                schema_data=schema.data if schema else b"",
                message_encoding=record.message_encoding,
            )
            by_id[record.id] = info
            out.channels[record.topic] = info
        elif isinstance(record, Metadata):
            out.metadata[record.name] = dict(record.metadata)
    return out


def read_channels(path: str | Path) -> dict[str, ChannelInfo]:
    """topic -> channel info (schema name/encoding/data, message encoding, message count)."""
    return summarize(path).channels


class SeqGaps:
    """Missing sequence numbers per topic, from the `seq` field of the messages.

    A jump forward counts the skipped numbers as gaps; a late arrival fills one back in
    (counted as reordered); a big jump back is a publisher restart (counted, not a gap).
    """

    RESTART_BACK = 1000

    def __init__(self) -> None:
        self._last: dict[str, int] = {}
        self.gaps: dict[str, int] = {}
        self.reordered: dict[str, int] = {}
        self.restarts: dict[str, int] = {}

    def see(self, topic: str, seq: int) -> None:
        last = self._last.get(topic)
        if last is None:
            self._last[topic] = seq
            self.gaps.setdefault(topic, 0)
            return
        if seq == last + 1:
            self._last[topic] = seq
        elif seq > last + 1:
            self.gaps[topic] = self.gaps.get(topic, 0) + (seq - last - 1)
            self._last[topic] = seq
        elif last - seq > self.RESTART_BACK or seq == 0:
            self.restarts[topic] = self.restarts.get(topic, 0) + 1
            self._last[topic] = seq
        else:
            self.reordered[topic] = self.reordered.get(topic, 0) + 1
            if self.gaps.get(topic, 0) > 0:
                self.gaps[topic] -= 1

    @property
    def total(self) -> int:
        return sum(self.gaps.values())
