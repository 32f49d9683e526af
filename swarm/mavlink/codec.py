"""MAVLink framing for many vehicles in one process: fast pack/parse, CRC, MAVLink 2 signing.

pymavlink's MAVLink object parses and packs in pure Python (tens of microseconds a message);
at 250 vehicles x 50 Hz x 3 telemetry messages that alone would fill a core. This module uses
pymavlink only for the message definitions (ids, CRC extras, wire layouts from the `common`
dialect) and does the framing itself with struct and a C CRC. The output is plain MAVLink 2
(payload truncation, optional signing) that pymavlink and MAVSDK decode; tests cross-check both
directions against pymavlink.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html): with a key, every
outgoing frame is signed (link id 0) and every incoming frame must carry a valid signature with
a timestamp newer than the last one of its (system, component, link) stream; a new stream may
not be more than one minute behind the local signing clock. Rejections are reported by reason.
"""

from __future__ import annotations

import binascii
import hashlib
import re
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from swarm.errors import VehicleError

__all__ = [
    "MAGIC_V1",
    "MAGIC_V2",
    "IFLAG_SIGNED",
    "MessageSpec",
    "spec",
    "crc16",
    "signing_timestamp",
    "Signing",
    "Packer",
    "Frame",
    "parse_datagram",
]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
_HEADER_V2 = 10
_HEADER_V1 = 6
# MAVLink signing time: units of 10 us since 2015-01-01 00:00 UTC.
_SIGNING_EPOCH_NS = 1_420_070_400 * 1_000_000_000
_SIGNING_UNIT_NS = 10_000
_ONE_MINUTE_UNITS = 6_000_000

try:  # fastcrc is a pymavlink dependency; the fallback keeps this module importable without it
    from fastcrc import crc16 as _fastcrc16

    def crc16(data: bytes | bytearray | memoryview) -> int:
        """CRC-16/MCRF4XX (the MAVLink X.25 checksum)."""
        return _fastcrc16.mcrf4xx(data)

except ImportError:  # pragma: no cover - exercised only without fastcrc
    # MCRF4XX is the bit-reflected form of CRC-CCITT: reflect the bytes, run binascii's
    # (unreflected) crc_hqx in C, reflect the 16-bit result.
    _REFLECT = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))

    def crc16(data: bytes | bytearray | memoryview) -> int:
        """CRC-16/MCRF4XX (the MAVLink X.25 checksum)."""
        r = binascii.crc_hqx(bytes(data).translate(_REFLECT), 0xFFFF)
        return (_REFLECT[r & 0xFF] << 8) | _REFLECT[r >> 8]


_FORMAT_RE = re.compile(r"(\d*)([a-zA-Z?])")


class MessageSpec:
    """Wire layout of one message, from pymavlink's generated class."""

    __slots__ = ("id", "name", "crc_extra", "struct", "length", "_fields", "_defaults")

    def __init__(self, cls: Any) -> None:
        self.id: int = cls.id
        self.name: str = cls.msgname
        self.crc_extra: int = cls.crc_extra
        self.struct: struct.Struct = cls.unpacker
        self.length: int = self.struct.size
        codes = _FORMAT_RE.findall(self.struct.format.lstrip("<"))
        if len(codes) != len(cls.ordered_fieldnames):
            raise VehicleError(f"cannot read the wire layout of {self.name}")
        fields: list[tuple[str, int]] = []  # (name, count of struct values; 0 = one string)
        for name, (count, code) in zip(cls.ordered_fieldnames, codes, strict=True):
            n = int(count) if count else 1
            fields.append((name, 0 if code == "s" else n))
        self._fields = tuple(fields)
        self._defaults = {
            name: (b"" if n == 0 else (0 if n == 1 else (0,) * n)) for name, n in fields
        }

    def pack(self, values: dict[str, Any]) -> bytes:
        """Full (untruncated) payload from field values; absent fields are zero."""
        args: list[Any] = []
        for name, n in self._fields:
            v = values.get(name, self._defaults[name])
            if n == 0:
                args.append(v.encode() if isinstance(v, str) else v)
            elif n == 1:
                args.append(v)
            else:
                v = list(v)
                args.extend(v + [0] * (n - len(v)))
        return self.struct.pack(*args)

    def unpack(self, payload: bytes) -> dict[str, Any]:
        """Field values from a payload (zero-extended to the full length first)."""
        if len(payload) < self.length:
            payload = payload + bytes(self.length - len(payload))
        raw = self.struct.unpack_from(payload)
        out: dict[str, Any] = {}
        i = 0
        for name, n in self._fields:
            if n == 0:
                out[name] = raw[i].split(b"\0", 1)[0].decode("ascii", "replace")
                i += 1
            elif n == 1:
                out[name] = raw[i]
                i += 1
            else:
                out[name] = raw[i : i + n]
                i += n
        return out


_SPECS: dict[int, MessageSpec] = {}
_CRC_EXTRA: dict[int, int] = {msgid: cls.crc_extra for msgid, cls in mavlink.mavlink_map.items()}
_BY_NAME = {cls.msgname: msgid for msgid, cls in mavlink.mavlink_map.items()}


def spec(name_or_id: str | int) -> MessageSpec:
    """The MessageSpec of a `common` message, by name ('COMMAND_LONG') or id."""
    msgid = _BY_NAME[name_or_id] if isinstance(name_or_id, str) else name_or_id
    s = _SPECS.get(msgid)
    if s is None:
        s = _SPECS[msgid] = MessageSpec(mavlink.mavlink_map[msgid])
    return s


def signing_timestamp(now_ns: int) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a wall-clock time."""
    return (now_ns - _SIGNING_EPOCH_NS) // _SIGNING_UNIT_NS


class Signing:
    """One vehicle's signing state: key, outgoing timestamp, incoming stream timestamps."""

    __slots__ = ("key", "link_id", "_tx_timestamp", "_local_timestamp", "_streams")

    def __init__(self, key: bytes, link_id: int = 0) -> None:
        if len(key) != 32:
            raise VehicleError(f"a MAVLink signing key has 32 bytes, got {len(key)}")
        self.key = key
        self.link_id = link_id
        self._tx_timestamp = 0
        self._local_timestamp = 0
        self._streams: dict[tuple[int, int, int], int] = {}

    def sign(self, frame: bytes, now_ns: int) -> bytes:
        """The 13-byte signature block for a frame (header with the signed flag + payload + crc)."""
        ts = max(signing_timestamp(now_ns), self._tx_timestamp + 1, self._local_timestamp)
        self._tx_timestamp = ts
        tail = bytes((self.link_id,)) + ts.to_bytes(6, "little")
        digest = hashlib.sha256(self.key + frame + tail).digest()
        return tail + digest[:6]

    def verify(self, frame: bytes, signature: bytes, sysid: int, compid: int, now_ns: int) -> str:
        """'' if the signature is valid and fresh, else the reason ('bad_signature', 'replay')."""
        link_id = signature[0]
        ts = int.from_bytes(signature[1:7], "little")
        digest = hashlib.sha256(self.key + frame + signature[:7]).digest()
        if digest[:6] != signature[7:13]:
            return "bad_signature"
        local = max(self._local_timestamp, signing_timestamp(now_ns))
        stream = (sysid, compid, link_id)
        last = self._streams.get(stream)
        if last is None:
            if ts + _ONE_MINUTE_UNITS < local:
                return "replay"
        elif ts <= last:
            return "replay"
        self._streams[stream] = ts
        self._local_timestamp = max(self._local_timestamp, ts)
        return ""


class Packer:
    """Frames messages from one (system, component): sequence numbers, CRC, truncation, signing."""

    __slots__ = ("sysid", "compid", "seq", "signing", "_ids")

    def __init__(self, sysid: int, compid: int = 1, signing: Signing | None = None) -> None:
        self.sysid = sysid
        self.compid = compid
        self.seq = 0
        self.signing = signing
        self._ids = bytes((sysid, compid))

    def frame(self, msgid: int, crc_extra: int, payload: bytes, now_ns: int = 0) -> bytes:
        """One MAVLink 2 frame. The payload is truncated of trailing zeros, as the spec asks."""
        body = payload.rstrip(b"\0") or b"\0"
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        signing = self.signing
        head = bytes(
            (
                MAGIC_V2,
                len(body),
                IFLAG_SIGNED if signing is not None else 0,
                0,
                seq,
            )
        ) + self._ids + msgid.to_bytes(3, "little")
        crc = crc16(head[1:] + body + bytes((crc_extra,)))
        frame = head + body + crc.to_bytes(2, "little")
        if signing is not None:
            frame += signing.sign(frame, now_ns)
        return frame

    def message(self, name: str, now_ns: int = 0, **values: Any) -> bytes:
        """A frame from field values (slow path, for low-rate messages)."""
        s = spec(name)
        return self.frame(s.id, s.crc_extra, s.pack(values), now_ns)


@dataclass(frozen=True, slots=True)
class Frame:
    """One checked frame from a datagram."""

    msgid: int
    sysid: int
    compid: int
    payload: bytes  # as on the wire (possibly truncated)
    version: int  # 1 or 2


def parse_datagram(
    data: bytes,
    signing: Signing | None,
    now_ns: int,
    errors: dict[str, int],
) -> list[Frame]:
    """Every valid frame of a datagram; each rejection counted in `errors` by reason.

    Reasons: 'garbage' (bytes outside any frame), 'truncated', 'bad_crc', 'unknown_msgid',
    'incompat_flags', and with signing 'unsigned', 'bad_signature', 'replay'. After a bad frame
    the parser resynchronises on the next magic byte, as a serial parser would.
    """
    frames: list[Frame] = []
    n = len(data)
    pos = 0
    skipped = False
    while pos < n:
        magic = data[pos]
        if magic == MAGIC_V2:
            if n - pos < _HEADER_V2 + 2:
                _bump(errors, "truncated")
                break
            plen = data[pos + 1]
            iflags = data[pos + 2]
            total = _HEADER_V2 + plen + 2 + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
            if n - pos < total:
                _bump(errors, "truncated")
                break
            msgid = data[pos + 7] | (data[pos + 8] << 8) | (data[pos + 9] << 16)
            crc_extra = _CRC_EXTRA.get(msgid)
            end = pos + _HEADER_V2 + plen
            if crc_extra is None:
                # Without the CRC extra the frame cannot be checked: it may be noise that
                # happens to start with a magic byte, so resynchronise byte by byte.
                _bump(errors, "unknown_msgid")
                pos += 1
                continue
            crc = data[end] | (data[end + 1] << 8)
            if crc16(data[pos + 1 : end] + bytes((crc_extra,))) != crc:
                _bump(errors, "bad_crc")
                pos += 1
                continue
            if iflags & ~IFLAG_SIGNED:
                _bump(errors, "incompat_flags")
                pos += total
                continue
            sysid = data[pos + 5]
            compid = data[pos + 6]
            if signing is not None:
                if not iflags & IFLAG_SIGNED:
                    _bump(errors, "unsigned")
                    pos += total
                    continue
                why = signing.verify(
                    data[pos : end + 2], data[end + 2 : end + 2 + SIGNATURE_LEN], sysid, compid, now_ns
                )
                if why:
                    _bump(errors, why)
                    pos += total
                    continue
            frames.append(Frame(msgid, sysid, compid, data[pos + _HEADER_V2 : end], 2))
            pos += total
        elif magic == MAGIC_V1:
            if n - pos < _HEADER_V1 + 2:
                _bump(errors, "truncated")
                break
            plen = data[pos + 1]
            total = _HEADER_V1 + plen + 2
            if n - pos < total:
                _bump(errors, "truncated")
                break
            msgid = data[pos + 5]
            crc_extra = _CRC_EXTRA.get(msgid)
            end = pos + _HEADER_V1 + plen
            if crc_extra is None:
                _bump(errors, "unknown_msgid")
                pos += 1
                continue
            crc = data[end] | (data[end + 1] << 8)
            if crc16(data[pos + 1 : end] + bytes((crc_extra,))) != crc:
                _bump(errors, "bad_crc")
                pos += 1
                continue
            if signing is not None:
                _bump(errors, "unsigned")
                pos += total
                continue
            frames.append(Frame(msgid, data[pos + 3], data[pos + 4], data[pos + _HEADER_V1 : end], 1))
            pos += total
        else:
            if not skipped:
                _bump(errors, "garbage")
                skipped = True
            nxt = _next_magic(data, pos + 1)
            if nxt < 0:
                break
            pos = nxt
    return frames


def _next_magic(data: bytes, start: int) -> int:
    a = data.find(b"\xfd", start)
    b = data.find(b"\xfe", start)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def _bump(errors: dict[str, int], why: str) -> None:
    errors[why] = errors.get(why, 0) + 1
