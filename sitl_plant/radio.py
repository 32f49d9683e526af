"""The plant's sockets: reading with kernel arrival stamps, sending, and the telemetry packing.

Telemetry (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE) is packed with struct straight
from the fleet's arrays and framed by swarm.mavlink.codec, one datagram per vehicle and
destination when bundled. Each goes out at the plant's telemetry rate unless the vehicle was
asked for another rate (MAV_CMD_SET_MESSAGE_INTERVAL, per vehicle and message, as PX4 honours
it: interval in us, -1 off, 0 back to the default rate). Replies go to the address the request came from; broadcasts go to
the vehicle's agent and to the ground station.
"""

from __future__ import annotations

import logging
import socket
import struct
from typing import Any

import numpy as np

from swarm.clock import NS_PER_S
from swarm.errors import VehicleError
from swarm.geo import ned_to_geodetic
from swarm.mavlink import codec
from swarm.mavlink.udp import NameCache

__all__ = ["RadioMixin", "arrival_ns", "SO_TIMESTAMPNS", "TELEMETRY_IDS"]

_log = logging.getLogger("sitl_plant")

# Hot-path payload layouts (wire order, checked against pymavlink's definitions at import).
_LOCAL = struct.Struct("<Iffffff")
_GLOBAL = struct.Struct("<IiiiihhhH")
_ATTITUDE = struct.Struct("<Iffffff")
_ID_LOCAL, _ID_GLOBAL, _ID_ATTITUDE = 32, 33, 30
# The streamed messages whose rate MAV_CMD_SET_MESSAGE_INTERVAL sets (in this order).
TELEMETRY_IDS = (_ID_LOCAL, _ID_GLOBAL, _ID_ATTITUDE)
_CRC_LOCAL = codec.spec(_ID_LOCAL).crc_extra
_CRC_GLOBAL = codec.spec(_ID_GLOBAL).crc_extra
_CRC_ATTITUDE = codec.spec(_ID_ATTITUDE).crc_extra
for _mid, _st in ((_ID_LOCAL, _LOCAL), (_ID_GLOBAL, _GLOBAL), (_ID_ATTITUDE, _ATTITUDE)):
    if codec.spec(_mid).struct.format.lstrip("<") != _st.format.lstrip("<"):
        raise VehicleError(f"pymavlink's layout of message {_mid} changed: update sitl_plant.radio")

# Kernel receive timestamps (Linux SO_TIMESTAMPNS; Python 3.11 does not name the constant).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_ANC_SIZE = socket.CMSG_SPACE(16)
_TIMESPEC = struct.Struct("@qq")


def arrival_ns(ancdata: list[tuple[int, int, bytes]], default: int) -> int:
    for level, kind, cdata in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= 16:
            sec, nsec = _TIMESPEC.unpack_from(cdata)
            return sec * NS_PER_S + nsec
    return default



class RadioMixin:
    """Socket I/O of the Plant (its sockets, packers, destinations and counters)."""

    cfg: Any
    clock: Any
    counters: Any
    fleet: Any
    n: int
    _socks: list[socket.socket]
    _stamped: bool
    _packers: list[codec.Packer]
    _agent_addr: list[tuple[str | None, int]]  # None: the name has not resolved yet (nothing sent)
    _gcs_addr: tuple[str | None, int] | None
    _names: NameCache

    # --- receiving -------------------------------------------------------------------
    def _read(self, i: int) -> list[tuple[int, bytes, tuple[str, int]]]:
        """Up to rx_budget datagrams of vehicle i: (arrival ns, data, sender)."""
        sock = self._socks[i]
        out: list[tuple[int, bytes, tuple[str, int]]] = []
        bump = self.counters.bump
        stamped = self._stamped
        now = self.clock.now_ns()
        for _ in range(self.cfg.rx_budget):
            try:
                if stamped:
                    data, anc, _flags, addr = sock.recvmsg(65535, _ANC_SIZE)
                    ts = arrival_ns(anc, now)
                else:
                    data, addr = sock.recvfrom(65535)
                    ts = now
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as exc:  # e.g. an ICMP error reported on the socket
                bump("rx_os_errors")
                _log.debug("vehicle %d: recvfrom: %r", i + 1, exc)
                return out
            out.append((ts, data, addr))
        bump("rx_budget_exhausted")
        return out

    # --- sending -------------------------------------------------------------------------
    def _sendto(self, i: int, data: bytes, addr: tuple[str | None, int]) -> None:
        if addr[0] is None:
            return  # its name has not resolved yet: as if the vehicle's agent were not there
        try:
            self._socks[i].sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.counters.bump("tx_dropped")
        except OSError as exc:
            self.counters.bump("tx_errors")
            _log.debug("vehicle %d: sendto %s: %r", i + 1, addr, exc)

    def _send_to(self, i: int, frames: list[bytes], addr: tuple[str | None, int]) -> None:
        if self.cfg.bundle:
            if frames:
                self._sendto(i, b"".join(frames), addr)
        else:
            for fr in frames:
                self._sendto(i, fr, addr)

    def _broadcast(self, i: int, frames: list[bytes]) -> None:
        """To the vehicle's agent and to the ground station."""
        self._send_to(i, frames, self._agent_addr[i])
        if self._gcs_addr is not None:
            self._send_to(i, frames, self._gcs_addr)

    def _send_heartbeat_now(self, i: int, now: int, requester: tuple[str, int]) -> None:
        name, values = self.fleet.heartbeat(i)
        frame = self._packers[i].message(name, now, **values)
        self._broadcast(i, [frame])
        if requester != self._agent_addr[i] and requester != self._gcs_addr:
            self._send_to(i, [frame], requester)

    def _destination(self, vehicle_id: int) -> str:
        """The host of a vehicle's agent (0: the ground station): --host, where '{id}' becomes
        the vehicle id (e.g. 'agent{id}' in docker-compose)."""
        name = self.cfg.host.replace("{id}", str(vehicle_id)) if vehicle_id else self.cfg.host
        return "127.0.0.1" if "{id}" in name else name  # a per-agent pattern's ground station: loopback

    def _refresh_destinations(self) -> None:
        """The latest addresses of the destinations' names (self._names resolves them in its own
        thread: no lookup ever blocks this loop)."""
        names = self._names
        self._agent_addr = [(names.lookup(self._destination(i + 1)), port)
                            for i, (_host, port) in enumerate(self._agent_addr)]
        if self._gcs_addr is not None:
            self._gcs_addr = (names.lookup(self._destination(0)), self._gcs_addr[1])

    def _send_slow(self, now: int) -> None:
        self._refresh_destinations()
        fleet = self.fleet
        for i in range(self.n):
            pk = self._packers[i]
            msgs = [fleet.heartbeat(i)] + fleet.slow_messages(i, now) + [fleet.home_position(i, now)]
            self._broadcast(i, [pk.message(name, now, **values) for name, values in msgs])

    def _send_telemetry(self, now: int, regular: bool = True) -> None:
        """The telemetry of every vehicle: at each regular tick (the plant's telemetry rate)
        the messages at their default rate, and whenever called the messages whose requested
        interval (MAV_CMD_SET_MESSAGE_INTERVAL: fleet.msg_interval_ns) has come due."""
        fleet = self.fleet
        if regular:
            self._ticks += 1
        intervals = fleet.msg_interval_ns
        explicit = fleet.msg_interval_explicit
        due_ns = fleet.msg_due_ns
        pos = fleet.pos
        vel = fleet.vel
        local = (pos - fleet.home_ned).tolist()
        vel_l = vel.tolist()
        geo = ned_to_geodetic(self.cfg.origin, pos)
        lat = np.rint(np.atleast_1d(geo.lat_deg) * 1e7).astype(np.int64).tolist()
        lon = np.rint(np.atleast_1d(geo.lon_deg) * 1e7).astype(np.int64).tolist()
        alt = np.rint(np.atleast_1d(geo.alt_m) * 1000.0).astype(np.int64).tolist()
        rel = np.rint((fleet.home_ned[:, 2] - pos[:, 2]) * 1000.0).astype(np.int64).tolist()
        vcm = np.clip(np.rint(vel * 100.0), -32768, 32767).astype(np.int64).tolist()
        hdg = (np.rint(np.degrees(fleet.yaw) % 360.0 * 100.0).astype(np.int64) % 36000).tolist()
        yaw = fleet.yaw.tolist()
        yaw_rate = fleet.yaw_rate.tolist()
        tb = fleet.time_boot_ms(now)
        pack_l, pack_g, pack_a = _LOCAL.pack, _GLOBAL.pack, _ATTITUDE.pack
        packers = self._packers
        agent_addr = self._agent_addr
        gcs = self._gcs_addr
        socks = self._socks
        bundle = self.cfg.bundle
        muted = getattr(self, "muted_vehicles", ())  # lockstep fault gates: stopped agents' vehicles
        for i in range(self.n):
            if i in muted:
                continue
            if explicit[i]:
                send = []
                for m in TELEMETRY_IDS:
                    interval = intervals[m][i]
                    if interval == 0:
                        send.append(regular)
                    elif interval < 0 or now < due_ns[m][i]:
                        send.append(False)
                    else:
                        send.append(True)
                        nxt = due_ns[m][i] + interval
                        due_ns[m][i] = nxt if nxt > now else now + interval
                send_l, send_g, send_a = send
                if not (send_l or send_g or send_a):
                    continue
            elif not regular:
                continue
            else:
                send_l = send_g = send_a = True
            x, y, z = local[i]
            vx, vy, vz = vel_l[i]
            vxc, vyc, vzc = vcm[i]
            frame = packers[i].frame
            frames = []
            if send_l:
                frames.append(frame(_ID_LOCAL, _CRC_LOCAL, pack_l(tb, x, y, z, vx, vy, vz), now))
            if send_g:
                frames.append(frame(_ID_GLOBAL, _CRC_GLOBAL, pack_g(tb, lat[i], lon[i], alt[i], rel[i], vxc, vyc, vzc, hdg[i]), now))
            if send_a:
                frames.append(frame(_ID_ATTITUDE, _CRC_ATTITUDE, pack_a(tb, 0.0, 0.0, yaw[i], 0.0, 0.0, yaw_rate[i]), now))
            sock = socks[i]
            try:
                dest = [a for a in (agent_addr[i], gcs) if a is not None and a[0] is not None]
                if bundle:
                    data = b"".join(frames)
                    for a in dest:
                        sock.sendto(data, a)
                else:
                    for data in frames:
                        for a in dest:
                            sock.sendto(data, a)
            except (BlockingIOError, InterruptedError):
                self.counters.bump("tx_dropped")
            except OSError:
                self.counters.bump("tx_errors")
