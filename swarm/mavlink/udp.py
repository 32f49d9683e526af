"""The bridge's UDP endpoint: its own socket reading, foreign-traffic filtering, a fixed destination.

pymavlink's udpin sockets answer every address they have heard from; that is right for PX4 (it
sends from the port it listens on) but wrong for a sender whose source port is not its
listening port, so `FixedDestination` pins every outgoing packet to one address, sent from the
bound socket.

Foreign traffic (anyone can send to the agent's port): the endpoint reads the socket itself
(1 MB receive buffer) and parses each datagram on its own, so a truncated or garbled datagram
cannot swallow the next one. Once the vehicle's first HEARTBEAT arrived (the link calls
`lock_address`), datagrams from any other address are dropped unparsed (a flood costs a
recvfrom each, not a parse); the endpoint moves to a new address only after the vehicle's
address has been silent for `relock_after_s` and a valid autopilot HEARTBEAT of the same system
id comes from it. Drops are counted on the link's LinkStats (foreign_address, bad_data).
"""

from __future__ import annotations

import errno
import importlib
import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from swarm.clock import Clock
from swarm.errors import VehicleError
from swarm.mavlink import codec

__all__ = [
    "LinkStats",
    "UdpEndpoint",
    "FixedDestination",
    "NameCache",
    "TelemetryMessage",
    "UdpConnection",
    "UDP_SCHEMES",
    "dialect",
    "check_port_free",
    "RCVBUF_BYTES",
    "BATCH",
]

_log = logging.getLogger(__name__)

RCVBUF_BYTES = 1 << 20
BATCH = 512  # datagrams read per wake-up before the reader sends its own heartbeat
_HEADER_LEN_V1 = 6  # pymavlink's parser starts every frame expecting this + 2 bytes


@dataclass
class LinkStats:
    """A vehicle link's counters (swarm.mavlink.link.VehicleLink.stats; the endpoint counts
    bad_data and foreign_address on it)."""

    received: int = 0
    bad_data: int = 0
    bad_data_reason: str = ""
    sent: int = 0
    heartbeats: int = 0
    callback_errors: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    # Dropped foreign traffic: datagrams from another address once the vehicle is known,
    # messages from another system id, COMMAND_ACKs addressed to someone else.
    foreign_address: int = 0
    foreign_system: int = 0
    foreign_ack: int = 0

    def dropped_counts(self) -> dict[str, int]:
        """The nonzero drop counters, named as AgentStatus.dropped names them."""
        counts = {
            "mavlink_bad_data": self.bad_data,
            "mavlink_foreign_address": self.foreign_address,
            "mavlink_foreign_system": self.foreign_system,
            "mavlink_foreign_ack": self.foreign_ack,
        }
        return {k: v for k, v in counts.items() if v}


# The stream the link asks for at its control rate (and GLOBAL_POSITION_INT at 1 Hz): an unsigned
# datagram of nothing else is decoded by swarm.mavlink.codec (struct and a C CRC) instead of
# pymavlink's parser, which costs about three times as much per message.
_TELEMETRY = {
    s.id: s for s in (codec.spec(n) for n in ("LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT"))
}


class TelemetryMessage:
    """A telemetry message decoded by swarm.mavlink.codec: its fields as attributes, and the
    accessors of pymavlink's messages that the link uses."""

    def __init__(self, name: str, sysid: int, compid: int, fields: dict[str, Any]) -> None:
        self.__dict__.update(fields)
        self._type = name
        self._src = sysid
        self._comp = compid

    def get_type(self) -> str:
        return self._type

    def get_srcSystem(self) -> int:
        return self._src

    def get_srcComponent(self) -> int:
        return self._comp


def parse_telemetry(data: bytes) -> list[TelemetryMessage] | None:
    """The messages of a clean, unsigned-link datagram of telemetry only; None for anything else
    (another message, a MAVLink 1 frame, any error), which pymavlink's parser then reads."""
    errors: dict[str, int] = {}
    frames = codec.parse_datagram(data, None, 0, errors)
    if errors or not frames:
        return None
    out = []
    for f in frames:
        spec = _TELEMETRY.get(f.msgid)
        if spec is None or f.version != 2:
            return None
        out.append(TelemetryMessage(spec.name, f.sysid, f.compid, spec.unpack(f.payload)))
    return out


# pymavlink connection strings of UDP sockets: scheme -> (bind and listen, broadcast).
UDP_SCHEMES = {"udpin": (True, False), "udp": (True, False), "udpout": (False, False), "udpbcast": (False, True)}


def dialect() -> Any:
    """The MAVLink 2 dialect module pymavlink's mavutil loads: $MAVLINK_DIALECT, default all."""
    return importlib.import_module(f"pymavlink.dialects.v20.{os.environ.get('MAVLINK_DIALECT', 'all')}")


_next_link_id = 0  # mavutil numbers the signed links of a process the same way


class UdpConnection:
    """What VehicleLink uses of pymavlink's mavudp (the socket as `port`, the MAVLink object as
    `mav`, the client set replies go to, signing), without importing pymavlink.mavutil: it
    loads the MAVLink 1 `all` dialect and its expression helpers (~7 MB of an agent's memory)
    that a UDP link never uses. The socket is bound and written to as mavudp does it; reading
    is the UdpEndpoint's. connection: udpin:HOST:PORT, udp:, udpout:, udpbcast:."""

    def __init__(self, connection: str, *, source_system: int = 255, source_component: int = 0) -> None:
        scheme, _, device = connection.partition(":")
        listen, broadcast = UDP_SCHEMES[scheme]
        parts = device.split(":")
        if len(parts) != 2:
            raise ValueError("UDP ports must be specified as host:port")
        host, port = parts[0], int(parts[1])
        self.port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp_server = listen
        self.broadcast = False
        try:
            if listen:
                self.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.port.bind((host, port))
            else:
                self.destination_addr = (host, port)
                if broadcast:
                    self.port.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
                    self.broadcast = True
        except OSError:
            self.port.close()
            raise
        self.port.setblocking(False)
        self.last_address: tuple[str, int] | None = None
        self.timeout = 0
        self.clients: set[tuple[str, int]] = set()
        self.clients_last_alive: dict[tuple[str, int], float] = {}
        self._resolved: str | None = None
        self.mav = dialect().MAVLink(self, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True

    def write(self, buf: bytes) -> None:
        """mavudp.write: to every client heard from (listening), else to the destination."""
        try:
            if self.udp_server:
                for address in list(self.clients):
                    self.port.sendto(buf, address)
            else:
                if self.last_address and self.broadcast:
                    self.destination_addr = self.last_address
                    self.broadcast = False
                    self.port.connect(self.destination_addr)
                if self.destination_addr[0] != self._resolved:
                    self._resolved = self.destination_addr[0]
                    self.destination_addr = (socket.gethostbyname(self._resolved), self.destination_addr[1])
                self.port.sendto(buf, self.destination_addr)
        except OSError:
            pass

    def post_message(self, msg: Any) -> None:
        """mavutil's per-message bookkeeping (latest message by type, loss counts): unused here."""

    def setup_signing(
        self, secret_key: bytes, sign_outgoing: bool = True, allow_unsigned_callback: Any = None
    ) -> None:
        """mavfile.setup_signing: the key, the next link id, the signing clock (10 us since 2015)."""
        global _next_link_id
        signing = self.mav.signing
        signing.secret_key = secret_key
        signing.sign_outgoing = sign_outgoing
        signing.allow_unsigned_callback = allow_unsigned_callback
        signing.link_id = _next_link_id
        _next_link_id = min(_next_link_id + 1, 255)
        signing.timestamp = int((max(time.time(), 1420070400) - 1420070400) * 100 * 1000)

    def close(self) -> None:
        self.port.close()


def check_port_free(connection: str, name: str) -> None:
    """Refuse a udpin: port that another socket holds.

    pymavlink binds udpin sockets with SO_REUSEADDR, so a second agent on the same port would
    bind too and silently take the vehicle's packets from the first. A plain bind (without
    SO_REUSEADDR) fails while any other socket holds the port.
    """
    if not connection.startswith("udpin:"):
        return
    host, _, port = connection[len("udpin:"):].rpartition(":")
    if not port.isdigit():
        return
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host or "0.0.0.0", int(port)))
    except OSError as exc:
        raise VehicleError(
            f"{name}: UDP port {port} is taken ({exc.strerror}): is another agent of"
            " this vehicle running?"
        ) from None
    finally:
        probe.close()


def _literal_ip(name: str) -> bool:
    try:
        socket.inet_aton(name)
        return name.count(".") == 3
    except OSError:
        return False


class NameCache:
    """Host names resolved off the sending thread (the plant's destinations, e.g. 'agent3' in
    docker-compose): `lookup` never blocks, it answers the latest address a daemon thread got,
    or None while a name never resolved. The thread looks every name up again each period_s,
    so a container that came back with a new address is followed; a lookup that fails keeps
    the last good address (a container going away must not cost the sender the resolver's
    timeouts, which hold a SIGTERM'd plant past its grace: seen in make test, exit 137).
    IP literals are answered at once and start no thread."""

    def __init__(self, names: list[str], period_s: float = 1.0) -> None:
        self._period_s = period_s
        self._addr: dict[str, str | None] = {n: (n if _literal_ip(n) else None) for n in names}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending = [n for n, a in self._addr.items() if a is None]
        for name in self._pending:  # one try now: names are usually up by the time we start
            self._resolve(name)
        if self._pending:
            self._thread = threading.Thread(target=self._run, name="name-cache", daemon=True)
            self._thread.start()

    def _resolve(self, name: str) -> None:
        try:
            self._addr[name] = socket.gethostbyname(name)
        except OSError:
            pass  # keep the last good address (or None)

    def _run(self) -> None:
        while not self._stop.wait(self._period_s):
            for name in self._pending:
                self._resolve(name)

    def lookup(self, name: str) -> str | None:
        return self._addr.get(name)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None


class FixedDestination:
    """Writes through the link's bound UDP socket to one fixed address (pymavlink's mav.file).

    A host name is resolved here, once, not by every sendto: a lookup per datagram costs a DNS
    query each time and, while the name does not resolve (a container not up yet), can block the
    reader thread that sends the link's heartbeat for the resolver's timeouts. A name that does
    not resolve yet is tried again at most once a second; datagrams meanwhile are dropped, as
    they would be on the way to a vehicle that is not there.
    """

    RETRY_S = 1.0

    def __init__(self, sock: Any, address: tuple[str, int], stats: Any) -> None:
        self._sock = sock
        self._name = address
        self._address: tuple[str, int] | None = None
        self._tried = -math.inf
        self._stats = stats
        self._resolve()

    def _resolve(self) -> None:
        self._tried = time.monotonic()
        host, port = self._name
        try:
            self._address = (socket.gethostbyname(host), int(port))
        except OSError:
            self._address = None

    def write(self, buf: bytes) -> None:
        if self._address is None:
            if time.monotonic() - self._tried < self.RETRY_S:
                return
            self._resolve()
            if self._address is None:
                return
        try:
            self._sock.sendto(buf, self._address)
            self._stats.sent += 1
        except OSError:
            pass  # UDP: an unreachable vehicle shows up as missing heartbeats, not as send errors


class UdpEndpoint:
    """Reads a pymavlink UDP connection's socket datagram by datagram (see the module doc).

    conn: the open pymavlink mavudp; stats: the link's LinkStats (bad_data, foreign_address are
    counted on it); send_lock: the lock the link holds around pymavlink's write (the client set
    changes under it); name: how errors and logs name the vehicle.
    """

    def __init__(
        self,
        conn: Any,
        stats: Any,
        send_lock: threading.Lock,
        name: Callable[[], str],
        relock_after_s: float = 3.0,
    ) -> None:
        self.conn = conn
        self.sock = conn.port
        self.stats = stats
        self.relock_after_s = relock_after_s
        self._send_lock = send_lock
        self._name = name
        self._vehicle_addr: tuple[str, int] | None = None
        self._vehicle_seen = 0.0  # time.monotonic() of the vehicle address's last datagram
        self._buf = bytearray(65536)
        self._view = memoryview(self._buf)
        self.rcvbuf_bytes = 0
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
            self.rcvbuf_bytes = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except OSError as exc:
            _log.warning("%s: cannot enlarge the UDP receive buffer: %r", name(), exc)

    @property
    def vehicle_address(self) -> tuple[str, int] | None:
        """The UDP address the vehicle sends from (None until its first heartbeat)."""
        return self._vehicle_addr

    def run(
        self,
        stop: threading.Event,
        clock: Clock,
        deliver: Callable[[Any, int, tuple[str, int]], None],
        is_vehicle_heartbeat: Callable[[Any], bool],
        idle: Callable[[], None],
    ) -> None:
        """Read until `stop`: every parsed message goes to deliver(msg, recv_ns, addr); idle()
        runs after each wake-up (the link's own heartbeat)."""
        while not stop.is_set():
            self.read(0.05, clock, deliver, is_vehicle_heartbeat)
            idle()

    def read(
        self,
        timeout_s: float,
        clock: Clock,
        deliver: Callable[[Any, int, tuple[str, int]], None],
        is_vehicle_heartbeat: Callable[[Any], bool],
    ) -> int:
        """One wake-up: wait up to timeout_s for a datagram, then read what is queued (at most
        BATCH); returns how many datagrams were read. Never raises for what a datagram does."""
        sock = self.sock
        view = self._view
        count = 0
        try:
            ready, _, _ = select.select([sock], [], [], max(timeout_s, 0.0))
            for _ in range(BATCH if ready else 0):
                try:
                    n, addr = sock.recvfrom_into(self._buf)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:
                    if exc.errno == errno.ECONNREFUSED:  # an ICMP error (udpbcast connects)
                        continue
                    raise
                count += 1
                self._datagram(view[:n], addr, clock.now_ns(), deliver, is_vehicle_heartbeat)
        except Exception as exc:  # the reader must survive anything a datagram does
            self.stats.bad_data += 1
            self.stats.bad_data_reason = repr(exc)[:200]
        return count

    def _datagram(
        self,
        data: memoryview,
        addr: tuple[str, int],
        recv_ns: int,
        deliver: Callable[[Any, int, tuple[str, int]], None],
        is_vehicle_heartbeat: Callable[[Any], bool],
    ) -> None:
        """One UDP datagram: filtered by its source address, then parsed on its own."""
        vehicle = self._vehicle_addr
        now = time.monotonic()
        relock = False
        if vehicle is not None:
            if addr == vehicle:
                self._vehicle_seen = now
            elif now - self._vehicle_seen < self.relock_after_s:
                self.stats.foreign_address += 1
                return
            else:
                relock = True  # the vehicle went silent: is this it, from a new address?
        msgs = self.parse_datagram(bytes(data))
        if relock:
            if not any(is_vehicle_heartbeat(m) for m in msgs):
                self.stats.foreign_address += 1
                return
            _log.warning("%s: now sends from %s:%d (was %s:%d)", self._name(), *addr, *vehicle)
            self.lock_address(addr)
        elif vehicle is None:
            self._remember_client(addr)
        conn = self.conn
        for msg in msgs:
            if msg.get_type() != "BAD_DATA" and not isinstance(msg, TelemetryMessage):
                conn.post_message(msg)
            deliver(msg, recv_ns, addr)

    def parse_datagram(self, data: bytes) -> list[Any]:
        """Every message of one datagram, parsed from an empty parser.

        A frame that does not end inside the datagram (truncated, or a bogus header whose length
        runs past the end) is skipped one byte at a time, so frames behind it still parse; the
        datagram then counts once as bad data.
        """
        mav = self.conn.mav
        if mav.signing.secret_key is None:
            telemetry = parse_telemetry(data)
            if telemetry is not None:
                return list(telemetry)
        msgs: list[Any] = []
        damaged = 0
        try:
            chunk = data
            while True:
                msg = mav.parse_char(chunk)
                chunk = b""
                if msg is None:
                    if mav.buf_len() == 0:
                        break
                    damaged = damaged or mav.buf_len()
                    mav.buf_index += 1  # resynchronise past this frame's start byte
                    mav.expected_length = _HEADER_LEN_V1 + 2
                    mav.have_prefix_error = False
                elif not (damaged and msg.get_type() == "BAD_DATA"):  # resync noise: counted once
                    msgs.append(msg)
            if damaged:
                self.stats.bad_data += 1
                self.stats.bad_data_reason = f"incomplete frame ({damaged} bytes left in a datagram)"
        except Exception as exc:  # pymavlink raises more than MAVError on hostile input
            self.stats.bad_data += 1
            self.stats.bad_data_reason = repr(exc)[:200]
        finally:
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = _HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
        return msgs

    def _remember_client(self, addr: tuple[str, int]) -> None:
        # What pymavlink's own recv() does, so its write() answers as before the vehicle is known.
        conn = self.conn
        if conn.udp_server:
            if addr not in conn.clients:
                with self._send_lock:
                    conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        elif conn.broadcast:
            conn.last_address = addr

    def lock_address(self, addr: tuple[str, int]) -> None:
        """From now on only `addr` is the vehicle; without a fixed destination, replies go only there too."""
        self._vehicle_addr = addr
        self._vehicle_seen = time.monotonic()
        conn = self.conn
        with self._send_lock:
            if conn.udp_server:
                conn.clients = {addr}
                conn.clients_last_alive = {addr: time.time()}
            elif conn.broadcast:
                conn.last_address = addr
