"""The live view: a Foxglove WebSocket server (foxglove-sdk) with the channels of a recording.

`LiveServer` serves channels named by their Zenoh keys, with the same schemas and encodings the
recording has (mcap_io.channel_format: JSON schemas for the project's messages, the SDK's
protobuf schemas for the viz/ scene and poses). It keeps the last message of every channel
and sends it to a client the moment the client subscribes, so a viewer that connects late sees
the design and the latest state, status and scene at once.

`LiveFeed` is what `swarm view` runs: every sample of swarm/<fleet>/** goes out as it came, and
the truth frames, statuses, control reports and fleet commands draw the scene exactly as the
recorder draws it (foxglove.VizBuilder), at `scene_hz`.

`stream_log` is `swarm replay FILE --view`: a recorded file's messages, in file order, at the
recording's timing divided by `speed`, each on a channel with the schema the file gives it
(old logs' JSON scenes stay JSON).

The server speaks the Foxglove WebSocket protocol; the foxglove-sdk names its subprotocol
"foxglove.sdk.v1" (the protocol of "foxglove.websocket.v1" under its new name), which current
Foxglove and Lichtblick offer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
from foxglove import Channel, Schema
from foxglove.websocket import Capability

from swarm.errors import RecordingError, WireError
from swarm.messages import DesignRecord, TruthFrame, decode
from swarm.recording.foxglove import VizBuilder
from swarm.recording.mcap_io import (
    ChannelFormat,
    ReadState,
    channel_format,
    fleet_of_topic,
    iter_records,
    message_type_for_key,
    summarize,
)

__all__ = ["DEFAULT_PORT", "LiveServer", "LiveFeed", "StreamResult", "stream_log", "log_formats"]

DEFAULT_PORT = 8765


class LiveServer:
    """A Foxglove WebSocket server on host:port (port 0: any free port, see .port).

    Use as a context manager, or close(). publish() never blocks on a slow viewer: the SDK
    queues per client and drops the oldest beyond `backlog` messages (None: the SDK's default).
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        name: str = "swarm",
        time_capability: bool = False,
        backlog: int | None = None,
        channels: dict[str, ChannelFormat] | None = None,
    ) -> None:
        self._context = foxglove.Context()
        self._lock = threading.Lock()
        self._channels: dict[str, Channel] = {}
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._subscribed: dict[int, set[str]] = {}  # client id -> topics it subscribed
        self._changed = threading.Condition(self._lock)
        for topic, fmt in (channels or {}).items():
            # Declared before the server starts, a channel is in the advertisement every client
            # gets on connecting (a channel added while a client connects can miss it).
            self._channel_locked(topic, fmt)
        caps = [Capability.Time] if time_capability else []
        self._time = time_capability
        try:
            self._server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self._context,
                server_listener=self,
                capabilities=caps,
                message_backlog_size=backlog,
            )
        except Exception as exc:  # the SDK raises its own RuntimeError (e.g. port in use)
            raise RecordingError(f"live view: cannot serve on {host}:{port}: {exc}") from None
        self.host = host

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        return self._server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel_locked(self, topic: str, fmt: ChannelFormat | None) -> Channel:
        channel = self._channels.get(topic)
        if channel is None:
            fmt = fmt or channel_format(topic)
            channel = self._channels[topic] = Channel(
                topic,
                schema=Schema(
                    name=fmt.schema_name, encoding=fmt.schema_encoding, data=fmt.schema_data
                ),
                message_encoding=fmt.message_encoding,
                context=self._context,
            )
        return channel

    def declare(self, topic: str, fmt: ChannelFormat | None = None) -> None:
        """Advertise a channel before its first message (with `fmt` or the recording's format
        of that key)."""
        with self._lock:
            self._channel_locked(topic, fmt)

    def publish(
        self, topic: str, data: bytes, log_time_ns: int, fmt: ChannelFormat | None = None
    ) -> None:
        """Send one message on `topic` (its channel is declared on first use)."""
        with self._lock:
            channel = self._channel_locked(topic, fmt)
            self._latest[topic] = (data, log_time_ns)
        channel.log(data, log_time=max(int(log_time_ns), 0))

    def wait_subscribed(self, topics: set[str], timeout_s: float) -> bool:
        """Block until one client has subscribed to every topic in `topics` (or the timeout)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not any(topics <= subs for subs in self._subscribed.values()):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
        return True

    def broadcast_time(self, stamp_ns: int) -> None:
        """Tell the viewers the data's clock (only with time_capability)."""
        if self._time:
            self._server.broadcast_time(max(int(stamp_ns), 0))

    def close(self) -> None:
        self._server.stop()

    # -- foxglove.websocket.ServerListener ----------------------------------------------------

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            latest = self._latest.get(channel.topic)
            target = self._channels.get(channel.topic)
            self._subscribed.setdefault(client.id, set()).add(channel.topic)
            self._changed.notify_all()
        if latest is not None and target is not None:
            data, log_time_ns = latest
            target.log(data, log_time=max(int(log_time_ns), 0), sink_id=client.id)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._subscribed.get(client.id, set()).discard(channel.topic)


class LiveFeed:
    """Feeds a LiveServer with a fleet's samples and the scene drawn from them."""

    def __init__(self, server: LiveServer, fleet: str, *, scene_hz: float = 20.0) -> None:
        self.server = server
        self.viz = VizBuilder(fleet, rate_hz=scene_hz)
        self._kinds: dict[str, type | None] = {}
        self.samples = 0
        self.undecodable = 0

    def feed(self, topic: str, payload: bytes, recv_ns: int) -> None:
        """One sample as it crossed the wire, received at recv_ns (garbage is passed on, and
        only counted here)."""
        self.server.publish(topic, payload, recv_ns)
        self.samples += 1
        try:
            kind = self._kinds[topic]
        except KeyError:
            kind = self._kinds[topic] = message_type_for_key(topic)
        if kind is DesignRecord:
            try:
                self.viz.set_design(decode(payload, DesignRecord))
            except WireError:
                self.undecodable += 1
        elif kind is TruthFrame:
            try:
                truth = decode(payload, TruthFrame)
            except WireError:
                self.undecodable += 1
                return
            fleet = fleet_of_topic(topic)
            if fleet and fleet != self.viz.fleet:
                self.viz.fleet = fleet
            try:
                extras = self.viz.from_truth(truth, recv_ns)
            except (ValueError, TypeError, ArithmeticError):
                self.undecodable += 1
                return
            for key, msg in extras:
                self.server.publish(key, msg.encode(), recv_ns)
        else:
            self.viz.observe(kind, payload, recv_ns)


def log_formats(path: str | Path) -> dict[str, ChannelFormat]:
    """topic -> the channel format a recorded file gives it."""
    return {
        topic: ChannelFormat(
            ch.schema_name, ch.schema_encoding, ch.schema_data, ch.message_encoding
        )
        for topic, ch in summarize(path).channels.items()
    }


@dataclass
class StreamResult:
    published: int
    span_s: float
    wall_s: float
    truncated: bool


def stream_log(
    server: LiveServer,
    path: str | Path,
    *,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    wait_s: float = 0.0,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> StreamResult:
    """Send every message of a recording to the server in file order, at its log-time spacing
    divided by speed (float("inf"): as fast as possible). Every channel is declared first; with
    wait_s > 0 the stream starts once a viewer subscribed to all of them (or after wait_s)."""
    if not speed > 0:
        raise RecordingError(f"--speed {speed}: must be > 0")
    formats = log_formats(path)
    for topic, fmt in formats.items():
        server.declare(topic, fmt)
    if wait_s > 0:
        # Every channel is advertised now: give a viewer the time to subscribe to all of them,
        # so it receives the whole log in order.
        server.wait_subscribed(set(formats), wait_s)
    state = ReadState()
    first_ns: int | None = None
    last_ns = 0
    started = clock()
    next_time_s = 0.0
    published = 0
    for rec in iter_records(path, state=state):
        if stop is not None and stop.is_set():
            break
        if first_ns is None:
            first_ns = rec.log_time_ns
        due_s = (rec.log_time_ns - first_ns) / 1e9 / speed
        ahead = due_s - (clock() - started)
        if ahead > 0:
            sleep(ahead)
        server.publish(rec.topic, rec.data, rec.log_time_ns, formats.get(rec.topic))
        published += 1
        last_ns = rec.log_time_ns
        if due_s >= next_time_s:
            server.broadcast_time(rec.log_time_ns)
            next_time_s = due_s + 0.1
    span = (last_ns - first_ns) / 1e9 if first_ns is not None else 0.0
    return StreamResult(published, span, clock() - started, state.truncated)
