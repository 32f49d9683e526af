"""A truncated MCAP (killed writer) rewritten as a valid one; `swarm recover` is its CLI.

A writer killed before finish() leaves no summary, so the seeking reader refuses the file.
Reading it front to back yields every completed chunk (and metadata record) until the first
broken record; those are written again, with their schemas, channels, times and sequence
numbers, into a complete indexed file. What was in the unfinished chunk is lost (the writer
closes a chunk at least every second, so that is about a second).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from swarm.errors import RecordingError
from swarm.recording.mcap_io import ReadState, raw_records

__all__ = ["RecoverResult", "recover", "default_output"]


@dataclass
class RecoverResult:
    out: str
    messages: int
    channels: int
    metadata: int
    start_ns: int | None
    end_ns: int | None
    truncated: bool
    reason: str

    @property
    def span_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9

    def text(self) -> str:
        state = f"input truncated ({self.reason})" if self.truncated else "input was complete"
        span = (
            f"spanning {self.span_s:.3f} s (log time {self.start_ns} .. {self.end_ns})"
            if self.start_ns is not None
            else "no messages"
        )
        return (
            f"recovered {self.messages} messages on {self.channels} channels and"
            f" {self.metadata} metadata records, {span}; {state} -> {self.out}"
        )


def default_output(path: Path) -> Path:
    """run.mcap -> run.recovered.mcap"""
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def recover(path: str | Path, out: str | Path | None = None) -> RecoverResult:
    """Rewrite everything complete in `path` into `out` (default: <stem>.recovered.mcap).

    out may be the input itself: the new file is written beside it and then replaces it.
    Nothing is written when the input is not an MCAP file.
    """
    src = Path(path)
    if not src.exists():
        raise RecordingError(f"{src}: no such file")
    with open(src, "rb") as probe:
        head = probe.read(len(MCAP0_MAGIC))
    if head != MCAP0_MAGIC[: len(head)]:
        raise RecordingError(f"{src} is not an MCAP file (magic {head!r})")
    dst = Path(out) if out is not None else default_output(src)
    same = dst.exists() and os.path.samefile(src, dst)
    target = dst.with_name(dst.name + ".tmp") if same else dst
    try:
        result = _rewrite(src, target)
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    if same:
        os.replace(target, dst)
    result.out = str(dst)
    return result


def _rewrite(src: Path, target: Path) -> RecoverResult:
    state = ReadState()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    messages = metadata = 0
    start_ns: int | None = None
    end_ns: int | None = None
    with open(target, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="", library="swarm-scaling recover")
        for record in raw_records(src, state):
            if isinstance(record, Message):
                cid = channel_ids.get(record.channel_id)
                if cid is None:
                    channel = pending_channels.get(record.channel_id)
                    if channel is None or (
                        channel.schema_id and channel.schema_id not in schema_ids
                    ):
                        continue  # its channel or schema record was lost: nothing can decode it
                    cid = channel_ids[record.channel_id] = writer.register_channel(
                        topic=channel.topic,
                        message_encoding=channel.message_encoding,
                        schema_id=schema_ids.get(channel.schema_id, 0),
                        metadata=dict(channel.metadata),
                    )
                writer.add_message(
                    channel_id=cid,
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                messages += 1
                start_ns = record.log_time if start_ns is None else min(start_ns, record.log_time)
                end_ns = record.log_time if end_ns is None else max(end_ns, record.log_time)
            elif isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(
                        name=record.name, encoding=record.encoding, data=record.data
                    )
            elif isinstance(record, Channel):
                # Registered lazily, so a channel whose messages were all lost is dropped too.
                pending_channels.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                metadata += 1
        writer.finish()
    return RecoverResult(
        out=str(target),
        messages=messages,
        channels=len(channel_ids),
        metadata=metadata,
        start_ns=start_ns,
        end_ns=end_ns,
        truncated=state.truncated,
        reason=state.error,
    )

