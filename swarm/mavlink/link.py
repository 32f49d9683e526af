"""A vehicle link over MAVLink (PX4 conventions): state in, arming, modes and body-frame velocities out.

    with VehicleLink(default_connection(3), out=default_out(3), system_id=3) as link:
        link.wait_heartbeat(timeout_s=10.0)
        state = link.wait_state()            # VehicleState, latest values, never blocks afterwards
        link.arm()
        link.start_offboard()                # streams zero setpoints for 1 s, then OFFBOARD
        link.send_velocity_body([1.0, 0.0, 0.0])
        link.hold()                          # or link.land()

Connections: any pymavlink connection string. The PX4 SITL convention for vehicle i is that it
sends from its own port 14580+i-1 to 14540+i-1, so the agent binds `udpin:0.0.0.0:14540+i-1`.
pymavlink's udpin sockets answer every address they have heard from; that is right for PX4 (it
sends from the port it listens on) but wrong for a sender whose source port is not its listening
port, so `out=(host, port)` pins every outgoing packet to one address, sent from the bound socket
(default for agent i: 127.0.0.1:14580+i-1).

Reading runs in a background thread that keeps the latest state: `state()` returns at once. The
measurement stamp maps the autopilot's time_boot_ms to the wall clock (a running minimum of
receive - boot time, which removes the network jitter; it follows clock drift slowly and resets
on an autopilot reboot). Positions: LOCAL_POSITION_NED (float metres) placed on the geodetic map
with the vehicle's local origin (from HOME_POSITION, or GPS_GLOBAL_ORIGIN), which avoids the
1e-7 degree (~1 cm) quantization of GLOBAL_POSITION_INT; GLOBAL_POSITION_INT is the fallback
until the origin is known.

MAVLink 2 signing: `key=<32 bytes>` signs everything sent and rejects unsigned packets (they are
counted as bad data). Errors are VehicleError naming the vehicle and, for a refusal, the
command and its MAV_RESULT.

Foreign traffic (anyone can send to the agent's port): on UDP connections (udpin:, udpout:,
udp:, udpbcast:) the bridge reads the socket itself (1 MB receive buffer) and parses each
datagram on its own, so a truncated or garbled datagram cannot swallow the next one. Once the
vehicle's first HEARTBEAT arrived, datagrams from any other address are dropped unparsed (a
flood costs a recvfrom each, not a parse); the link moves to a new address only after the
vehicle's address has been silent for `relock_after_s` and a valid autopilot HEARTBEAT of the
same system id comes from it. Messages from another system id and COMMAND_ACKs addressed to
another system/component are ignored. All of it is counted: `stats.dropped_counts()` is what
AgentStatus.dropped carries (mavlink_bad_data, mavlink_foreign_address, mavlink_foreign_system,
mavlink_foreign_ack). Other connections (serial, tcp) are read through pymavlink as before.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: signing needs MAVLink 2

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from swarm import geo  # noqa: E402
from swarm.clock import Clock, WallClock  # noqa: E402
from swarm.errors import VehicleError  # noqa: E402

__all__ = [
    "VehicleState",
    "VehicleLink",
    "LinkStats",
    "default_connection",
    "default_out",
    "parse_out",
    "load_key",
    "px4_custom_mode",
    "px4_mode_name",
    "result_name",
    "command_name",
    "BootClockMap",
    "OriginEstimate",
    "VELOCITY_YAW_RATE_MASK",
    "PX4_OFFBOARD",
    "PX4_HOLD",
    "PX4_LAND",
    "DEFAULT_AGENT_PORT_BASE",
    "DEFAULT_PLANT_PORT_BASE",
]

_log = logging.getLogger(__name__)
mavlink = mavutil.mavlink

DEFAULT_AGENT_PORT_BASE = 14540
DEFAULT_PLANT_PORT_BASE = 14580

# type_mask: ignore position (1|2|4), acceleration (64|128|256) and yaw (1024); use the velocity
# and the yaw rate (commanded 0, so the heading stays where it is).
VELOCITY_YAW_RATE_MASK = 1479

# PX4 custom modes: main mode in bits 16..23, sub mode in bits 24..31.
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_OFFBOARD = px4_custom_mode(6)
PX4_HOLD = px4_custom_mode(4, 3)  # AUTO.LOITER ("Hold" in QGroundControl)
PX4_LAND = px4_custom_mode(4, 6)  # AUTO.LAND


def px4_mode_name(custom_mode: int) -> str:
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    name = _PX4_MAIN.get(main, f"MODE{main}")
    if main == 4:
        name += "." + _PX4_AUTO_SUB.get(sub, str(sub))
    return name


def _enum_name(enum: str, value: int) -> str:
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}({value})"


def result_name(result: int) -> str:
    return _enum_name("MAV_RESULT", result)


def command_name(command: int) -> str:
    return _enum_name("MAV_CMD", command)


def default_connection(agent_id: int, agent_port_base: int = DEFAULT_AGENT_PORT_BASE) -> str:
    """The PX4 offboard-API link of vehicle `agent_id`: where the vehicle sends its telemetry."""
    return f"udpin:0.0.0.0:{agent_port_base + agent_id - 1}"


def default_out(agent_id: int, plant_port_base: int = DEFAULT_PLANT_PORT_BASE) -> tuple[str, int]:
    """Where vehicle `agent_id` listens (PX4 SITL: 14580 + i - 1)."""
    return ("127.0.0.1", plant_port_base + agent_id - 1)


def parse_out(text: str) -> tuple[str, int]:
    """'HOST:PORT' (or 'udp:HOST:PORT') -> (host, port)."""
    body = text[4:] if text.startswith(("udp:", "udpout:")) else text
    body = body.split(":", 1)[1] if text.startswith("udpout:") else body
    host, sep, port = body.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise VehicleError(f"--mavlink-out {text!r}: expected HOST:PORT")
    return host, int(port)


def load_key(path: str | Path) -> bytes:
    """A MAVLink 2 signing key file: exactly 32 raw bytes, or 64 hex digits."""
    data = Path(path).read_bytes()
    if len(data) != 32:
        text = data.strip()
        try:
            data = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            data = b""
        if len(data) != 32:
            raise VehicleError(f"signing key {str(path)!r} must hold 32 bytes (raw or 64 hex digits)")
    return data


@dataclass(frozen=True)
class VehicleState:
    """Latest navigation state of the vehicle, units and frames in the names.

    stamp_ns: the measurement instant on the wall clock (autopilot time_boot_ms mapped to wall
    time); received_ns: when the packet arrived. position_local_ned_m is relative to the
    vehicle's own local origin (its home), velocity_ned_m_s is in NED (the same axes for every
    vehicle); alt_m is above mean sea level; relative_alt_m above home.
    """

    system_id: int
    stamp_ns: int
    received_ns: int
    time_boot_ms: int
    position_local_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float
    yaw_rad: float
    geodetic_source: str  # "local+origin" (precise) or "global_position_int" (1e-7 deg steps)
    updates: int  # number of position updates so far


@dataclass
class LinkStats:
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


class BootClockMap:
    """Maps the autopilot's time_boot_ms to wall-clock ns.

    offset = running minimum of (receive ns - boot ns): the packet that was delayed least gives
    the best offset (it includes the smallest one-way latency, which one-way timing cannot
    separate). The minimum may rise by `drift_ppm` (autopilot crystals drift), and it resets when
    the boot time goes backwards (a reboot) or the mapping drifts far off. time_boot_ms is
    truncated to whole milliseconds, so the instant lies in [mapped, mapped + 1 ms] and not after
    the arrival: the stamp is the middle of that interval (no half-millisecond bias).
    """

    def __init__(self, drift_ppm: float = 50.0, resolution_ns: int = 1_000_000) -> None:
        self._drift = drift_ppm * 1e-6
        self._resolution_ns = resolution_ns
        self._offset_ns: int | None = None
        self._last_recv_ns = 0
        self._last_boot_ms = -1
        self._late = 0

    def reset(self) -> None:
        self._offset_ns = None
        self._late = 0

    def stamp_ns(self, time_boot_ms: int, recv_ns: int) -> int:
        boot_ns = int(time_boot_ms) * 1_000_000
        sample = recv_ns - boot_ns
        if self._offset_ns is None or time_boot_ms + 1000 < self._last_boot_ms:
            self._offset_ns = sample
        else:
            allowed = self._offset_ns + int(self._drift * max(recv_ns - self._last_recv_ns, 0))
            self._offset_ns = min(allowed, sample)
            # A mapping that puts every measurement > 0.5 s before its arrival is wrong (the
            # wall clock stepped): start again.
            self._late = self._late + 1 if sample - self._offset_ns > 500_000_000 else 0
            if self._late > 50:
                self._offset_ns = sample
                self._late = 0
        self._last_recv_ns = recv_ns
        self._last_boot_ms = time_boot_ms
        lo = boot_ns + self._offset_ns
        hi = min(lo + self._resolution_ns, recv_ns)
        return (lo + hi) // 2


class OriginEstimate:
    """The vehicle's local origin on the geodetic map, finer than its 1e-7 degree messages.

    Start: the reported origin (HOME_POSITION shifted by its local x, y, z; or GPS_GLOBAL_ORIGIN),
    rounded to 1e-7 degrees (~1 cm). Refinement: every GLOBAL_POSITION_INT paired with the
    LOCAL_POSITION_NED of the same time_boot_ms gives one sample of (global - local) whose
    rounding error differs from one position to the next; their mean converges on the true origin.
    Only samples taken after the vehicle moved >= 2 cm count (a parked vehicle repeats one
    rounding error). A reported origin that moves by more than 1 m (an estimator reset) restarts.
    """

    MIN_STEP_M = 0.02
    RESET_M = 1.0

    def __init__(self) -> None:
        self.reported: geo.Geodetic | None = None
        self.source = ""
        self._sum = [0.0, 0.0, 0.0]
        self._count = 0
        self._last_local: tuple[float, float, float] | None = None

    @property
    def samples(self) -> int:
        return self._count

    def report(self, origin: geo.Geodetic, source: str) -> None:
        origin = geo.Geodetic(float(origin.lat_deg), float(origin.lon_deg), float(origin.alt_m))
        if self.reported is not None:
            moved = geo.geodetic_difference_ned(origin, self.reported, self.reported)
            if float(np.linalg.norm(moved)) < self.RESET_M:
                return  # the same origin, reported again
        self.reported = origin
        self.source = source
        self._sum = [0.0, 0.0, 0.0]
        self._count = 0
        self._last_local = None

    def add(self, lat_e7: int, lon_e7: int, alt_mm: int, local_ned_m: tuple[float, float, float]) -> None:
        ref = self.reported
        if ref is None:
            return
        last = self._last_local
        if last is not None and math.dist(last, local_ned_m) < self.MIN_STEP_M:
            return
        self._last_local = local_ned_m
        ned = geo.geodetic_to_ned(ref, lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
        for k in range(3):
            self._sum[k] += float(ned[k]) - local_ned_m[k]
        self._count += 1

    def origin(self) -> geo.Geodetic | None:
        if self.reported is None:
            return None
        if self._count == 0:
            return self.reported
        mean = [v / self._count for v in self._sum]
        return geo.ned_to_geodetic(self.reported, mean)


class _FixedDestination:
    """Writes through the link's bound UDP socket to one fixed address."""

    def __init__(self, sock: Any, address: tuple[str, int], stats: LinkStats) -> None:
        self._sock = sock
        self._address = address
        self._stats = stats

    def write(self, buf: bytes) -> None:
        try:
            self._sock.sendto(buf, self._address)
            self._stats.sent += 1
        except OSError:
            pass  # UDP: an unreachable vehicle shows up as missing heartbeats, not as send errors


_UDP_RCVBUF_BYTES = 1 << 20
_UDP_BATCH = 512  # datagrams read per wake-up before the reader sends its own heartbeat


class VehicleLink:
    """One MAVLink vehicle. A context manager; opening binds the socket and starts the reader."""

    # Datagrams from a new address are considered (for a vehicle that restarted elsewhere) only
    # after the vehicle's address has been silent this long.
    relock_after_s = 3.0

    def __init__(
        self,
        connection: str,
        *,
        out: tuple[str, int] | str | None = None,
        system_id: int | None = None,
        key: bytes | None = None,
        source_system: int = 245,
        source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
        clock: Clock | None = None,
        stamp_from_boot_time: bool = True,
        heartbeat_period_s: float = 1.0,
    ) -> None:
        """system_id: the vehicle's MAV_SYS_ID if known (others are ignored); None = the first heard."""
        self.connection = connection
        self.out = parse_out(out) if isinstance(out, str) else out
        self.expected_system = system_id
        self.key = key
        self.source_system = source_system
        self.source_component = source_component
        self.clock = clock or WallClock()
        self.stamp_from_boot_time = stamp_from_boot_time
        self.heartbeat_period_s = heartbeat_period_s
        self.stats = LinkStats()
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._boot_map = BootClockMap()
        self._system_id: int | None = None
        self._component_id = 1
        self._heartbeat: Any = None
        self._heartbeat_ns = 0
        self._acks: dict[int, tuple[int, int, int]] = {}  # command -> (result, recv_ns, counter)
        self._ack_counter = 0
        self._local: Any = None
        self._local_stamp_ns = 0
        self._local_recv_ns = 0
        self._global: Any = None
        self._attitude: Any = None
        self._origin = OriginEstimate()
        self._landed_state: int | None = None
        self._state: VehicleState | None = None
        self._updates = 0
        self._last_heartbeat_sent = 0.0
        self._udp: Any = None  # the pymavlink UDP socket the bridge reads itself
        self._vehicle_addr: tuple[str, int] | None = None
        self._vehicle_seen = 0.0  # time.monotonic() of the vehicle address's last datagram
        self.rcvbuf_bytes = 0  # the UDP receive buffer the kernel granted
        # Called in the reader thread with every new state (keep it short: it delays reading).
        self.on_state: Callable[[VehicleState], None] | None = None

    # --- lifecycle ---------------------------------------------------------------------------

    @property
    def name(self) -> str:
        ident = self._system_id or self.expected_system
        return f"vehicle {ident}" if ident is not None else f"vehicle on {self.connection}"

    def _check_port_free(self) -> None:
        # pymavlink binds udpin sockets with SO_REUSEADDR, so a second agent on the same port
        # would bind too and silently take the vehicle's packets from the first. A plain bind
        # (without SO_REUSEADDR) fails while any other socket holds the port: refuse clearly.
        if not self.connection.startswith("udpin:"):
            return
        host, _, port = self.connection[len("udpin:"):].rpartition(":")
        if not port.isdigit():
            return
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind((host or "0.0.0.0", int(port)))
        except OSError as exc:
            raise VehicleError(
                f"{self.name}: UDP port {port} is taken ({exc.strerror}): is another agent of"
                " this vehicle running?"
            ) from None
        finally:
            probe.close()

    def open(self) -> VehicleLink:
        if self._conn is not None:
            return self
        self._check_port_free()
        try:
            conn = mavutil.mavlink_connection(
                self.connection,
                source_system=self.source_system,
                source_component=self.source_component,
            )
        except Exception as exc:  # pymavlink raises OSError, ValueError, SerialException...
            raise VehicleError(f"cannot open MAVLink connection {self.connection!r}: {exc}") from None
        conn.mav.robust_parsing = True
        self._udp = None
        self._vehicle_addr = None
        if isinstance(conn, mavutil.mavudp):
            self._udp = conn.port
            try:
                self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF_BYTES)
                self.rcvbuf_bytes = self._udp.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            except OSError as exc:
                _log.warning("%s: cannot enlarge the UDP receive buffer: %r", self.name, exc)
        if self.out is not None:
            sock = getattr(conn, "port", None)
            if sock is None or not hasattr(sock, "sendto"):
                conn.close()
                raise VehicleError(f"out={self.out} needs a UDP connection, not {self.connection!r}")
            conn.mav.file = _FixedDestination(sock, self.out, self.stats)
        if self.key is not None:
            if len(self.key) != 32:
                conn.close()
                raise VehicleError(f"signing key must be 32 bytes, got {len(self.key)}")
            conn.setup_signing(self.key, sign_outgoing=True, allow_unsigned_callback=None)
        self._conn = conn
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="mavlink-reader", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    def __enter__(self) -> VehicleLink:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- reading -----------------------------------------------------------------------------

    @property
    def vehicle_address(self) -> tuple[str, int] | None:
        """The UDP address the vehicle sends from (None until its first heartbeat, or not UDP)."""
        return self._vehicle_addr

    def _reader(self) -> None:
        if self._udp is not None:
            self._read_udp()
            return
        conn = self._conn
        while not self._stop.is_set():
            try:
                conn.select(0.05)
                while not self._stop.is_set():
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    self._handle(msg, self.clock.now_ns())
            except Exception as exc:  # a garbled datagram must not kill the reader
                self.stats.bad_data += 1
                self.stats.bad_data_reason = repr(exc)[:200]
            self._maybe_send_heartbeat()

    def _read_udp(self) -> None:
        sock = self._udp
        buf = bytearray(65536)
        view = memoryview(buf)
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([sock], [], [], 0.05)
                for _ in range(_UDP_BATCH if ready else 0):
                    try:
                        n, addr = sock.recvfrom_into(buf)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError as exc:
                        if exc.errno == errno.ECONNREFUSED:  # an ICMP error (udpbcast connects)
                            continue
                        raise
                    self._datagram(view[:n], addr, self.clock.now_ns())
            except Exception as exc:  # the reader must survive anything a datagram does
                self.stats.bad_data += 1
                self.stats.bad_data_reason = repr(exc)[:200]
            self._maybe_send_heartbeat()

    def _datagram(self, data: memoryview, addr: tuple[str, int], recv_ns: int) -> None:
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
        msgs = self._parse_datagram(bytes(data))
        if relock:
            if not any(self._is_vehicle_heartbeat(m) for m in msgs):
                self.stats.foreign_address += 1
                return
            _log.warning("%s: now sends from %s:%d (was %s:%d)", self.name, *addr, *vehicle)
            self._lock_address(addr)
        elif vehicle is None:
            self._remember_client(addr)
        conn = self._conn
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                conn.post_message(msg)
            self._handle(msg, recv_ns, addr)

    def _parse_datagram(self, data: bytes) -> list[Any]:
        """Every message of one datagram, parsed from an empty parser.

        A frame that does not end inside the datagram (truncated, or a bogus header whose length
        runs past the end) is skipped one byte at a time, so frames behind it still parse; the
        datagram then counts once as bad data.
        """
        mav = self._conn.mav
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
                    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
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
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
            mav.have_prefix_error = False
        return msgs

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        return (
            msg.get_type() == "HEARTBEAT"
            and msg.get_srcSystem() == self._system_id
            and msg.get_srcComponent() == 1
            and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        )

    def _remember_client(self, addr: tuple[str, int]) -> None:
        # What pymavlink's own recv() does, so its write() answers as before the vehicle is known.
        conn = self._conn
        if conn.udp_server:
            if addr not in conn.clients:
                with self._send_lock:
                    conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        elif conn.broadcast:
            conn.last_address = addr

    def _lock_address(self, addr: tuple[str, int]) -> None:
        """From now on only `addr` is the vehicle; without out=, replies go only there too."""
        self._vehicle_addr = addr
        self._vehicle_seen = time.monotonic()
        conn = self._conn
        with self._send_lock:
            if conn.udp_server:
                conn.clients = {addr}
                conn.clients_last_alive = {addr: time.time()}
            elif conn.broadcast:
                conn.last_address = addr

    def _maybe_send_heartbeat(self) -> None:
        now = time.monotonic()
        if self.heartbeat_period_s > 0 and now - self._last_heartbeat_sent >= self.heartbeat_period_s:
            self._last_heartbeat_sent = now
            self._send(
                "heartbeat_send",
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )

    def _handle(self, msg: Any, recv_ns: int, addr: tuple[str, int] | None = None) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.stats.bad_data += 1
            self.stats.bad_data_reason = str(getattr(msg, "reason", ""))[:200]
            return
        src = msg.get_srcSystem()
        ours = self._system_id if self._system_id is not None else self.expected_system
        if ours is not None and src != ours:
            self.stats.foreign_system += 1
            if kind == "HEARTBEAT":
                self.stats.by_type["FOREIGN_HEARTBEAT"] = self.stats.by_type.get("FOREIGN_HEARTBEAT", 0) + 1
            return
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != 1 or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return  # another GCS or a companion computer, not the autopilot
            with self._cond:
                if self._system_id is None:
                    self._system_id = src
                self._heartbeat = msg
                self._heartbeat_ns = recv_ns
                self.stats.heartbeats += 1
                self._cond.notify_all()
            if addr is not None and self._vehicle_addr is None:
                self._lock_address(addr)
            return
        if self._system_id is None:
            return
        self.stats.received += 1
        self.stats.by_type[kind] = self.stats.by_type.get(kind, 0) + 1
        if kind == "LOCAL_POSITION_NED":
            self._local = msg
            self._local_recv_ns = recv_ns
            self._local_stamp_ns = self._stamp(msg.time_boot_ms, recv_ns)
            self._publish_state(recv_ns, from_local=True)
        elif kind == "GLOBAL_POSITION_INT":
            self._global = msg
            loc = self._local
            if loc is not None and loc.time_boot_ms == msg.time_boot_ms:
                self._origin.add(msg.lat, msg.lon, msg.alt, (float(loc.x), float(loc.y), float(loc.z)))
            # Position updates come from LOCAL_POSITION_NED when it streams; the global message
            # drives them only on vehicles without it (or before it arrives).
            if self._local is None or recv_ns - self._local_recv_ns > 1_000_000_000:
                self._publish_state(recv_ns, from_local=False)
        elif kind == "ATTITUDE":
            self._attitude = msg
        elif kind == "COMMAND_ACK":
            # MAVLink 2 extensions, 0 (= everyone) from senders that do not fill them.
            if int(getattr(msg, "target_system", 0)) not in (0, self.source_system) or int(
                getattr(msg, "target_component", 0)
            ) not in (0, self.source_component):
                self.stats.foreign_ack += 1
                return
            with self._cond:
                self._ack_counter += 1
                self._acks[int(msg.command)] = (int(msg.result), recv_ns, self._ack_counter)
                self._cond.notify_all()
        elif kind == "HOME_POSITION":
            origin = geo.ned_to_geodetic(
                geo.Geodetic(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3),
                [-msg.x, -msg.y, -msg.z],
            )
            self._set_origin(origin, "home_position")
        elif kind == "GPS_GLOBAL_ORIGIN":
            self._set_origin(
                geo.Geodetic(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3),
                "gps_global_origin",
            )
        elif kind == "EXTENDED_SYS_STATE":
            self._landed_state = int(msg.landed_state)

    def _set_origin(self, origin: geo.Geodetic, source: str) -> None:
        with self._cond:
            self._origin.report(origin, source)
            self._cond.notify_all()

    def _stamp(self, time_boot_ms: int, recv_ns: int) -> int:
        if not self.stamp_from_boot_time:
            return recv_ns
        return self._boot_map.stamp_ns(time_boot_ms, recv_ns)

    def _publish_state(self, recv_ns: int, *, from_local: bool) -> None:
        loc, glo, att = self._local, self._global, self._attitude
        origin = self._origin.origin()
        if glo is None and origin is None:
            return  # no geodetic reference yet
        if att is not None:
            yaw = float(att.yaw)
        elif glo is not None and glo.hdg != 65535:
            yaw = math.radians(glo.hdg / 100.0)
        else:
            return
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        if from_local and loc is not None:
            ned = (float(loc.x), float(loc.y), float(loc.z))
            vel = (float(loc.vx), float(loc.vy), float(loc.vz))
            stamp, boot_ms = self._local_stamp_ns, int(loc.time_boot_ms)
        else:
            ned = (float(loc.x), float(loc.y), float(loc.z)) if loc is not None else (math.nan,) * 3
            vel = (glo.vx / 100.0, glo.vy / 100.0, glo.vz / 100.0)
            stamp, boot_ms = self._stamp(glo.time_boot_ms, recv_ns), int(glo.time_boot_ms)
        if origin is not None and loc is not None and from_local:
            g = geo.ned_to_geodetic(origin, ned)
            lat, lon, alt = float(g.lat_deg), float(g.lon_deg), float(g.alt_m)
            rel_alt = -ned[2]
            source = "local+origin"
        elif glo is not None:
            lat, lon, alt = glo.lat * 1e-7, glo.lon * 1e-7, glo.alt * 1e-3
            rel_alt = glo.relative_alt * 1e-3
            source = "global_position_int"
        else:
            return
        self._updates += 1
        state = VehicleState(
            system_id=self._system_id or 0,
            stamp_ns=stamp,
            received_ns=recv_ns,
            time_boot_ms=boot_ms,
            position_local_ned_m=ned,
            velocity_ned_m_s=vel,
            lat_deg=lat,
            lon_deg=lon,
            alt_m=alt,
            relative_alt_m=rel_alt,
            yaw_rad=yaw,
            geodetic_source=source,
            updates=self._updates,
        )
        with self._cond:
            self._state = state
            self._cond.notify_all()
        callback = self.on_state
        if callback is not None:
            try:
                callback(state)
            except Exception as exc:  # the reader must survive a consumer's bug
                self.stats.callback_errors += 1
                _log.warning("%s: on_state callback failed: %r", self.name, exc)

    # --- queries -----------------------------------------------------------------------------

    @property
    def system_id(self) -> int | None:
        return self._system_id

    def state(self) -> VehicleState | None:
        """The latest state (never blocks); None until the first position arrived."""
        return self._state

    @property
    def armed(self) -> bool:
        hb = self._heartbeat
        return bool(hb is not None and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def custom_mode(self) -> int | None:
        hb = self._heartbeat
        return int(hb.custom_mode) if hb is not None else None

    @property
    def mode_name(self) -> str:
        mode = self.custom_mode
        return px4_mode_name(mode) if mode is not None else "unknown"

    @property
    def in_offboard(self) -> bool:
        mode = self.custom_mode
        return mode is not None and ((mode >> 16) & 0xFF) == 6

    @property
    def landed_state(self) -> int | None:
        return self._landed_state

    @property
    def origin(self) -> geo.Geodetic | None:
        """The local origin in use (refined), None until the vehicle reported one."""
        return self._origin.origin()

    @property
    def origin_samples(self) -> int:
        return self._origin.samples

    def heartbeat_age_s(self) -> float:
        if self._heartbeat is None:
            return math.inf
        return (self.clock.now_ns() - self._heartbeat_ns) / 1e9

    def wait_heartbeat(self, timeout_s: float = 10.0) -> int:
        """Block until the autopilot's HEARTBEAT; returns its system id."""
        self._require_open()
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._heartbeat is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    where = f" (sending to {self.out[0]}:{self.out[1]})" if self.out else ""
                    raise VehicleError(
                        f"no heartbeat from {self.name} on {self.connection}{where} within "
                        f"{timeout_s:g} s: is the vehicle or the SITL plant running, on these ports?"
                    )
                self._cond.wait(min(left, 0.1))
            return int(self._system_id or 0)

    def wait_state(self, timeout_s: float = 5.0, *, need_origin_s: float = 1.0) -> VehicleState:
        """Block until a position arrived (first asking for the local origin, up to need_origin_s)."""
        self.wait_heartbeat(timeout_s)
        self.request_origin()
        deadline = time.monotonic() + timeout_s
        origin_deadline = time.monotonic() + need_origin_s
        with self._cond:
            while True:
                state = self._state
                if state is not None and (
                    state.geodetic_source == "local+origin" or time.monotonic() > origin_deadline
                ):
                    return state
                left = deadline - time.monotonic()
                if left <= 0:
                    raise VehicleError(
                        f"{self.name} sends heartbeats but no position (LOCAL_POSITION_NED with "
                        f"HOME_POSITION, or GLOBAL_POSITION_INT, and ATTITUDE) within {timeout_s:g} s"
                    )
                self._cond.wait(min(left, 0.05))

    # --- sending -----------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._conn is None:
            raise VehicleError(f"{self.name}: the link is not open")

    def _send(self, method: str, *args: Any) -> None:
        conn = self._conn
        if conn is None:
            return
        with self._send_lock:
            getattr(conn.mav, method)(*args)

    def _target(self) -> tuple[int, int]:
        if self._system_id is None:
            raise VehicleError(f"{self.name}: no heartbeat yet (call wait_heartbeat first)")
        return self._system_id, self._component_id

    def send_velocity_body(self, velocity_body_m_s: Sequence[float]) -> None:
        """SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_BODY_NED, velocity + zero yaw rate.

        Body NED rotates by the heading only: x forward, y right, z down (m/s).
        """
        vx, vy, vz = (float(v) for v in velocity_body_m_s)
        if not all(math.isfinite(v) for v in (vx, vy, vz)):
            raise VehicleError(f"{self.name}: refusing a non-finite velocity ({vx}, {vy}, {vz})")
        system, component = self._target()
        boot_ms = int(self._local.time_boot_ms) if self._local is not None else 0
        self._send(
            "set_position_target_local_ned_send",
            boot_ms,
            system,
            component,
            mavlink.MAV_FRAME_BODY_NED,
            VELOCITY_YAW_RATE_MASK,
            0.0,
            0.0,
            0.0,
            vx,
            vy,
            vz,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )

    def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        timeout_s: float = 0.5,
        retries: int = 3,
        in_progress_timeout_s: float = 5.0,
    ) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; returns MAV_RESULT_ACCEPTED.

        Re-sends (confirmation + 1) after each timeout. Raises VehicleError naming the command
        and the result when the vehicle refuses, or when it never answers.
        """
        self._require_open()
        system, component = self._target()
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for attempt in range(retries + 1):
            with self._cond:
                baseline = self._ack_counter
            self._send("command_long_send", system, component, command, attempt, *p)
            deadline = time.monotonic() + timeout_s
            with self._cond:
                while True:
                    got = self._acks.get(command)
                    if got is not None and got[2] > baseline:
                        result = got[0]
                        if result == mavlink.MAV_RESULT_IN_PROGRESS:
                            baseline = got[2]
                            deadline = time.monotonic() + in_progress_timeout_s
                        elif result == mavlink.MAV_RESULT_ACCEPTED:
                            return result
                        else:
                            raise VehicleError(
                                f"{self.name} refused {command_name(command)}: {result_name(result)}",
                                result=result,
                                command=command,
                            )
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(min(left, 0.05))
        raise VehicleError(
            f"{self.name} did not acknowledge {command_name(command)} "
            f"({retries + 1} attempts, {timeout_s:g} s each; heartbeat age {self.heartbeat_age_s():.1f} s)",
            command=command,
        )

    def request_message(self, message_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE, fire and forget (the message itself is the answer)."""
        system, component = self._target()
        self._send(
            "command_long_send", system, component, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            float(message_id), 0, 0, 0, 0, 0, 0,
        )

    def request_origin(self) -> None:
        if self._origin.reported is None:
            self.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)

    def arm(self, **kw: Any) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], **kw)

    def disarm(self, **kw: Any) -> None:
        self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0.0], **kw)

    def set_mode(self, custom_mode: int, **kw: Any) -> None:
        """MAV_CMD_DO_SET_MODE with a PX4 custom mode (main/sub)."""
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        self.command_long(
            mavlink.MAV_CMD_DO_SET_MODE,
            [float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)],
            **kw,
        )

    def set_mode_offboard(self, **kw: Any) -> None:
        """Switch to OFFBOARD; setpoints must already stream (PX4 refuses otherwise)."""
        self.set_mode(PX4_OFFBOARD, **kw)

    def start_offboard(self, stream_s: float = 1.0, rate_hz: float = 20.0) -> None:
        """Stream zero velocity setpoints for stream_s, then switch to OFFBOARD (blocking)."""
        end = time.monotonic() + stream_s
        while time.monotonic() < end:
            self.send_velocity_body((0.0, 0.0, 0.0))
            time.sleep(1.0 / rate_hz)
        self.send_velocity_body((0.0, 0.0, 0.0))
        self.set_mode_offboard()

    def hold(self, **kw: Any) -> None:
        """PX4 Hold (AUTO.LOITER): the vehicle stops and keeps its position."""
        self.set_mode(PX4_HOLD, **kw)

    def land(self, **kw: Any) -> None:
        """MAV_CMD_NAV_LAND at the current position."""
        self.command_long(mavlink.MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan], **kw)

    def state_or_raise(self, max_age_s: float) -> VehicleState:
        state = self._state
        if state is None:
            raise VehicleError(f"{self.name}: no state received")
        age = (self.clock.now_ns() - state.received_ns) / 1e9
        if age > max_age_s:
            raise VehicleError(f"{self.name}: last state {age:.2f} s old (limit {max_age_s:g} s)")
        return state
