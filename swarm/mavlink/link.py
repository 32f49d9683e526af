"""A vehicle link over MAVLink (PX4 or ArduPilot Copter): state in, arming, modes and body-frame
velocities out. What differs between the autopilots is asked of swarm.mavlink.autopilot.

    with VehicleLink(default_connection(3), out=default_out(3), system_id=3) as link:
        link.wait_heartbeat(timeout_s=10.0)
        state = link.wait_state()            # VehicleState, latest values, never blocks afterwards
        link.arm()
        link.start_offboard()                # streams zero setpoints for 1 s, then OFFBOARD
        link.send_velocity_body([1.0, 0.0, 0.0])
        link.hold()                          # or link.land()

Connections: any pymavlink connection string. The PX4 SITL convention for vehicle i is that it
sends from its own port 14580+i-1 to 14540+i-1, so the agent binds `udpin:0.0.0.0:14540+i-1`
(swarm.mavlink.conventions.default_connection); `out=(host, port)` pins every outgoing packet to
one address (default for agent i: 127.0.0.1:14580+i-1; see swarm.mavlink.udp).

Reading runs in a background thread that keeps the latest state: `state()` returns at once; or,
with `reader_thread=False`, in the caller's thread: it calls `read_until_ns(deadline)` where it
would sleep (the agent's control loop: one thread wakes for MAVLink and for the tick, not two),
and every blocking call of the link (wait_heartbeat, wait_state, command_long, start_offboard)
reads while it waits. The
measurement stamp maps the autopilot's time_boot_ms to the wall clock, and positions are
LOCAL_POSITION_NED (float metres) placed on the geodetic map with the vehicle's local origin
(swarm.mavlink.timesync); GLOBAL_POSITION_INT is the fallback until the origin is known.

MAVLink 2 signing: `key=<32 bytes>` (swarm.mavlink.signing.load_key) signs everything sent and
rejects unsigned packets (they are counted as bad data). Errors are VehicleError naming the
vehicle and, for a refusal, the command and its MAV_RESULT.

Foreign traffic: on UDP connections (udpin:, udpout:, udp:, udpbcast:) swarm.mavlink.udp reads
the socket itself and drops datagrams from other addresses once the vehicle is known. Messages
from another system id and COMMAND_ACKs addressed to another system/component are ignored. All
of it is counted: `stats.dropped_counts()` is what AgentStatus.dropped carries
(mavlink_bad_data, mavlink_foreign_address, mavlink_foreign_system, mavlink_foreign_ack). Other
connections (serial, tcp) are read through pymavlink.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: signing needs MAVLink 2

from swarm import geo  # noqa: E402
from swarm.clock import Clock, WallClock  # noqa: E402
from swarm.errors import VehicleError  # noqa: E402
from swarm.mavlink.autopilot import Autopilot, autopilot_named, autopilot_of_heartbeat  # noqa: E402
from swarm.mavlink.commands import VehicleCommands  # noqa: E402
from swarm.mavlink.conventions import parse_out  # noqa: E402
from swarm.mavlink.timesync import BootClockMap, OriginEstimate  # noqa: E402
from swarm.mavlink.udp import (  # noqa: E402
    UDP_SCHEMES,
    FixedDestination,
    LinkStats,
    UdpConnection,
    UdpEndpoint,
    check_port_free,
    dialect,
)

__all__ = ["VehicleState", "VehicleLink", "LinkStats"]

_log = logging.getLogger(__name__)
mavlink = dialect()  # the one pymavlink's mavutil would load (UDP links never import mavutil)


def _open_connection(connection: str, source_system: int, source_component: int) -> Any:
    if connection.partition(":")[0] in UDP_SCHEMES:
        return UdpConnection(connection, source_system=source_system, source_component=source_component)
    from pymavlink import mavutil  # serial, TCP, ...: pymavlink's own connections

    return mavutil.mavlink_connection(connection, source_system=source_system, source_component=source_component)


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


class VehicleLink(VehicleCommands):
    """One MAVLink vehicle. A context manager; opening binds the socket and starts the reader."""

    # Datagrams from a new address are considered (for a vehicle that restarted elsewhere) only
    # after the vehicle's address has been silent this long (applies to the UDP endpoint).
    _relock_after_s = 3.0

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
        autopilot: str = "auto",
        sim_epoch_ns: int | None = None,
        reader_thread: bool = True,
    ) -> None:
        """system_id: the vehicle's MAV_SYS_ID if known (others are ignored); None = the first heard.

        autopilot: "px4" | "ardupilot" | "auto" (recognised from the vehicle's HEARTBEAT); a
        vehicle whose HEARTBEAT announces another autopilot than the one named is an error.

        sim_epoch_ns: a lockstep plant (sitl_plant.lockstep): its time_boot_ms is simulated time
        since this epoch, so states are stamped sim_epoch_ns + time_boot_ms exactly (no
        BootClockMap); receive times and heartbeat ages stay on `clock`.

        reader_thread=False: no reader thread; the link is read by whoever calls read_until_ns
        (or any blocking call of the link), from one thread only, which on_state runs in.
        """
        self.connection = connection
        self.autopilot_choice = autopilot
        self._autopilot: Autopilot | None = autopilot_named(autopilot)
        self._autopilot_error = ""
        self.out = parse_out(out) if isinstance(out, str) else out
        self.expected_system = system_id
        self.key = key
        self.source_system = source_system
        self.source_component = source_component
        self.clock = clock or WallClock()
        self.stamp_from_boot_time = stamp_from_boot_time
        self.sim_epoch_ns = sim_epoch_ns
        self.heartbeat_period_s = heartbeat_period_s
        self.reader_thread = reader_thread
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
        self._published_boot_ms: int | None = None  # the LOCAL_POSITION_NED instant last published
        self._global: Any = None
        self._attitude: Any = None
        self._origin = OriginEstimate()
        self._landed_state: int | None = None
        self._state: VehicleState | None = None
        self._updates = 0
        self._last_heartbeat_sent = 0.0
        self._udp: UdpEndpoint | None = None  # UDP connections: the bridge reads the socket itself
        # Called in the reading thread with every new state (keep it short: it delays reading).
        self.on_state: Callable[[VehicleState], None] | None = None

    # --- lifecycle ---------------------------------------------------------------------------

    @property
    def name(self) -> str:
        ident = self._system_id or self.expected_system
        return f"vehicle {ident}" if ident is not None else f"vehicle on {self.connection}"

    @property
    def relock_after_s(self) -> float:
        return self._udp.relock_after_s if self._udp is not None else self._relock_after_s

    @relock_after_s.setter
    def relock_after_s(self, value: float) -> None:
        self._relock_after_s = value
        if self._udp is not None:
            self._udp.relock_after_s = value

    @property
    def rcvbuf_bytes(self) -> int:
        """The UDP receive buffer the kernel granted (0: not UDP)."""
        return self._udp.rcvbuf_bytes if self._udp is not None else 0

    def open(self) -> VehicleLink:
        if self._conn is not None:
            return self
        check_port_free(self.connection, self.name)
        try:
            conn = _open_connection(self.connection, self.source_system, self.source_component)
        except Exception as exc:  # pymavlink raises OSError, ValueError, SerialException...
            raise VehicleError(f"cannot open MAVLink connection {self.connection!r}: {exc}") from None
        conn.mav.robust_parsing = True
        self._udp = None
        if isinstance(conn, UdpConnection):
            self._udp = UdpEndpoint(
                conn, self.stats, self._send_lock, lambda: self.name, self._relock_after_s
            )
        if self.out is not None:
            sock = getattr(conn, "port", None)
            if sock is None or not hasattr(sock, "sendto"):
                conn.close()
                raise VehicleError(f"out={self.out} needs a UDP connection, not {self.connection!r}")
            conn.mav.file = FixedDestination(sock, self.out, self.stats)
        if self.key is not None:
            if len(self.key) != 32:
                conn.close()
                raise VehicleError(f"signing key must be 32 bytes, got {len(self.key)}")
            conn.setup_signing(self.key, sign_outgoing=True, allow_unsigned_callback=None)
        self._conn = conn
        self._stop.clear()
        if self.reader_thread:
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
        return self._udp.vehicle_address if self._udp is not None else None

    def _reader(self) -> None:
        if self._udp is not None:
            self._udp.run(
                self._stop, self.clock, self._handle, self._is_vehicle_heartbeat, self._maybe_send_heartbeat
            )
            return
        while not self._stop.is_set():
            self._read_once(0.05)

    def _read_once(self, timeout_s: float) -> None:
        """One wake-up of the reader: what arrived within timeout_s, then the link's heartbeat."""
        udp = self._udp
        if udp is not None:
            udp.read(timeout_s, self.clock, self._handle, self._is_vehicle_heartbeat)
        else:
            conn = self._conn
            try:
                conn.select(timeout_s)
                while not self._stop.is_set():
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    self._handle(msg, self.clock.now_ns())
            except Exception as exc:  # a garbled datagram must not kill the reader
                self.stats.bad_data += 1
                self.stats.bad_data_reason = repr(exc)[:200]
        self._maybe_send_heartbeat()

    def read_until_ns(self, deadline_ns: int, clock: Clock | None = None) -> None:
        """reader_thread=False: read the link until `clock` (default the link's) reaches
        deadline_ns, handling each datagram as it arrives; with the thread: sleep until then."""
        clock = clock or self.clock
        if self._thread is not None or self._conn is None:
            clock.sleep_until_ns(deadline_ns)
            return
        while True:
            remaining_ns = deadline_ns - clock.now_ns()
            if remaining_ns <= 0:
                return
            self._read_once(min(remaining_ns, 50_000_000) / 1e9)

    def _wait(self, timeout_s: float) -> None:
        """Under self._cond: wait for the reader (its notify), or without one read here."""
        if self._thread is not None or self._conn is None:
            self._cond.wait(timeout_s)
        else:
            self._read_once(timeout_s)  # self._cond is an RLock: _handle takes it again

    def _pause_s(self, seconds: float) -> None:
        """time.sleep, reading the link meanwhile when no thread does."""
        if self._thread is not None or self._conn is None:
            time.sleep(seconds)
            return
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self._read_once(left)

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        return (
            msg.get_type() == "HEARTBEAT"
            and msg.get_srcSystem() == self._system_id
            and msg.get_srcComponent() == 1
            and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
        )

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
                if self._heartbeat is None:
                    self._recognise_autopilot(int(msg.autopilot))
                self._heartbeat = msg
                self._heartbeat_ns = recv_ns
                self.stats.heartbeats += 1
                self._cond.notify_all()
            udp = self._udp
            if addr is not None and udp is not None and udp.vehicle_address is None:
                udp.lock_address(addr)
            return
        if self._system_id is None:
            return
        self.stats.received += 1
        self.stats.by_type[kind] = self.stats.by_type.get(kind, 0) + 1
        if kind == "LOCAL_POSITION_NED":
            self._local = msg
            self._local_recv_ns = recv_ns
            self._local_stamp_ns = self._stamp(msg.time_boot_ms, recv_ns)
            if int(msg.time_boot_ms) != self._published_boot_ms:
                self._publish_state(recv_ns, from_local=True)
            # else: a repeat of the instant already published (a lockstep plant repeats its
            # telemetry while sim time stands). Published again it would carry the ATTITUDE and
            # the origin samples that came after the first copy: a second, different state with
            # the same stamp, and which of the two a neighbour holds would depend on wall time.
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

    def _recognise_autopilot(self, autopilot_id: int) -> None:
        named = self._autopilot
        if named is None:
            try:
                self._autopilot = autopilot_of_heartbeat(autopilot_id)
            except VehicleError as exc:
                self._autopilot_error = f"{self.name}: {exc}"
        elif named.autopilot_id != autopilot_id:
            try:
                heard = autopilot_of_heartbeat(autopilot_id).label
            except VehicleError:
                heard = f"autopilot {autopilot_id}"
            self._autopilot_error = (
                f"{self.name} announces {heard} (HEARTBEAT autopilot {autopilot_id}) but"
                f" --autopilot {named.name} was given (or use --autopilot auto)"
            )

    def _set_origin(self, origin: geo.Geodetic, source: str) -> None:
        with self._cond:
            self._origin.report(origin, source)
            self._cond.notify_all()

    def _stamp(self, time_boot_ms: int, recv_ns: int) -> int:
        if self.sim_epoch_ns is not None:
            return self.sim_epoch_ns + int(time_boot_ms) * 1_000_000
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
            self._published_boot_ms = boot_ms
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
    def autopilot(self) -> Autopilot | None:
        """The autopilot the link flies: named, or recognised from the first HEARTBEAT."""
        return self._autopilot

    def _flown(self) -> Autopilot:
        if self._autopilot_error:
            raise VehicleError(self._autopilot_error)
        autopilot = self._autopilot
        if autopilot is None:
            raise VehicleError(f"{self.name}: no heartbeat yet, autopilot unknown (call wait_heartbeat first)")
        return autopilot

    @property
    def mode_name(self) -> str:
        mode = self.custom_mode
        autopilot = self._autopilot
        if mode is None or autopilot is None:
            return "unknown"
        return autopilot.mode_name(mode)

    @property
    def in_offboard(self) -> bool:
        """In the mode that follows setpoints: OFFBOARD on PX4, GUIDED on ArduPilot."""
        mode = self.custom_mode
        autopilot = self._autopilot
        return mode is not None and autopilot is not None and autopilot.in_setpoint_mode(mode)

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
                self._wait(min(left, 0.1))
            self._flown()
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
                self._wait(min(left, 0.05))

    def state_or_raise(self, max_age_s: float) -> VehicleState:
        state = self._state
        if state is None:
            raise VehicleError(f"{self.name}: no state received")
        age = (self.clock.now_ns() - state.received_ns) / 1e9
        if age > max_age_s:
            raise VehicleError(f"{self.name}: last state {age:.2f} s old (limit {max_age_s:g} s)")
        return state
