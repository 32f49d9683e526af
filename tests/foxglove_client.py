"""What a Foxglove viewer does, for the tests: decode protobuf messages with the schema they came
with, and talk the Foxglove WebSocket protocol (v1) to a live server.

The foxglove-sdk's server speaks the protocol under the subprotocol name "foxglove.sdk.v1"; the
client offers that and the original "foxglove.websocket.v1" (the same protocol), as Foxglove
and Lichtblick do.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from dataclasses import dataclass, field
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 0x01


@cache
def _message_class(name: str, schema: bytes):
    files = descriptor_pb2.FileDescriptorSet.FromString(schema)
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode_protobuf(name: str, schema: bytes, data: bytes) -> dict[str, Any]:
    """A protobuf message as a dict (field names as in the .proto, defaults included)."""
    msg = _message_class(name, bytes(schema)).FromString(bytes(data))
    return json_format.MessageToDict(
        msg, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )


def decode_message(channel: dict[str, Any], data: bytes) -> Any:
    """Decode one message of an advertised channel (protobuf or json)."""
    if channel["encoding"] == "protobuf":
        return decode_protobuf(channel["schemaName"], base64.b64decode(channel["schema"]), data)
    if channel["encoding"] == "json":
        return json.loads(data)
    raise ValueError(f"channel {channel['topic']}: encoding {channel['encoding']!r}")


@dataclass
class Received:
    channel_id: int
    log_time_ns: int
    data: bytes
    wall_s: float


@dataclass
class Session:
    subprotocol: str = ""
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    messages: list[Received] = field(default_factory=list)

    def by_topic(self, topic: str) -> list[Received]:
        ids = {cid for cid, c in self.channels.items() if c["topic"] == topic}
        return [m for m in self.messages if m.channel_id in ids]

    def topics(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()}


async def _watch(url: str, seconds: float, subscribe: Any, session: Session, until: Any) -> None:
    import websockets

    async with websockets.connect(
        url, subprotocols=SUBPROTOCOLS, max_size=None, close_timeout=1
    ) as ws:
        session.subprotocol = ws.subprotocol or ""
        sub_ids: dict[int, int] = {}  # subscription id -> channel id
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if until is not None and until(session):
                return
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                return  # the server stopped: what it sent is all there is
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    session.server_info = msg
                elif msg["op"] == "advertise":
                    new = []
                    for channel in msg["channels"]:
                        session.channels[channel["id"]] = channel
                        if subscribe(channel["topic"]):
                            new.append(channel["id"])
                    subs = []
                    for cid in new:
                        sid = len(sub_ids) + 1
                        sub_ids[sid] = cid
                        subs.append({"id": sid, "channelId": cid})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif msg["op"] == "unadvertise":
                    for cid in msg["channelIds"]:
                        session.channels.pop(cid, None)
            elif raw and raw[0] == OP_MESSAGE_DATA:
                sid, log_time = struct.unpack_from("<IQ", raw, 1)
                session.messages.append(
                    Received(sub_ids[sid], log_time, bytes(raw[13:]), time.monotonic())
                )


def watch(
    url: str,
    seconds: float,
    subscribe: Any = lambda _topic: True,
    until: Any = None,
) -> Session:
    """Connect, subscribe to every advertised channel whose topic `subscribe` accepts, and
    collect messages for `seconds` (or until `until(session)` is true)."""
    session = Session()
    asyncio.run(_watch(url, seconds, subscribe, session, until))
    return session
