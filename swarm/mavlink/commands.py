"""Commanding a vehicle: setpoints, COMMAND_LONG with its acknowledgement, and the procedures
(arm, modes, take-off, hold, land) each autopilot wants, from swarm.mavlink.autopilot.

`VehicleCommands` is the sending half of VehicleLink (swarm.mavlink.link), which holds the
connection, the reader and the acknowledgements this half waits for.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

from swarm import geo
from swarm.errors import VehicleError
from swarm.mavlink import codec
from swarm.mavlink.autopilot import Autopilot
from swarm.mavlink.conventions import (
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_TAKEOFF,
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    LOCKSTEP_TICK_MASK,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_RESULT,
    VELOCITY_YAW_RATE_MASK,
    command_name,
    frame_name,
    result_name,
)
from swarm.mavlink.timesync import OriginEstimate

_MSG_ID_ATTITUDE, _MSG_ID_LOCAL_POSITION_NED, _MSG_ID_GLOBAL_POSITION_INT = 30, 32, 33

__all__ = ["VehicleCommands", "send_velocity_target"]

_ACCEPTED = MAV_RESULT["ACCEPTED"]
_IN_PROGRESS = MAV_RESULT["IN_PROGRESS"]
_MSG_ID_HOME_POSITION = 242


_SETPOINT = codec.spec("SET_POSITION_TARGET_LOCAL_NED")
_MAVLINK2_DIALECTS = "pymavlink.dialects.v20."  # a v10 MAVLink object frames MAVLink 1: pymavlink packs


def send_velocity_target(
    mav: Any,
    target_system: int,
    target_component: int,
    velocity_m_s: Sequence[float],
    *,
    frame: int = MAV_FRAME_BODY_NED,
    type_mask: int = VELOCITY_YAW_RATE_MASK,
    yaw_rad: float = 0.0,
    yaw_rate_rad_s: float = 0.0,
    time_boot_ms: int = 0,
) -> None:
    """One SET_POSITION_TARGET_LOCAL_NED velocity setpoint through a pymavlink MAVLink object.

    Unsigned, the frame is packed by swarm.mavlink.codec (byte for byte what pymavlink packs,
    tests/test_commands.py, at a third of the cost: the agent sends one per control tick) and
    written as pymavlink's send() writes it, with its sequence number. Signed, pymavlink packs
    it (its signing state numbers every signed frame), as it does for a MAVLink 1 dialect."""
    vx, vy, vz = (float(v) for v in velocity_m_s)
    if mav.signing.sign_outgoing or not type(mav).__module__.startswith(_MAVLINK2_DIALECTS):
        mav.set_position_target_local_ned_send(
            time_boot_ms,
            target_system,
            target_component,
            frame,
            type_mask,
            0.0,
            0.0,
            0.0,
            vx,
            vy,
            vz,
            0.0,
            0.0,
            0.0,
            yaw_rad,
            yaw_rate_rad_s,
        )
        return
    payload = _SETPOINT.struct.pack(
        time_boot_ms, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, float(yaw_rad), float(yaw_rate_rad_s),
        type_mask, target_system, target_component, frame,
    )
    packer = codec.Packer(mav.srcSystem, mav.srcComponent)
    packer.seq = mav.seq
    buf = packer.frame(_SETPOINT.id, _SETPOINT.crc_extra, payload)
    mav.file.write(buf)
    mav.seq = packer.seq
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)


class VehicleCommands:
    """Sending to the vehicle (mixed into VehicleLink, whose state these attributes are)."""

    _conn: Any
    _cond: threading.Condition
    _send_lock: threading.Lock
    _acks: dict[int, tuple[int, int, int]]
    _ack_counter: int
    _local: Any
    _origin: OriginEstimate
    _system_id: int | None
    _component_id: int
    name: str
    origin: geo.Geodetic | None

    def _flown(self) -> Autopilot:
        raise NotImplementedError  # VehicleLink's

    def heartbeat_age_s(self) -> float:
        raise NotImplementedError  # VehicleLink's

    def _wait(self, timeout_s: float) -> None:
        raise NotImplementedError  # VehicleLink's: under _cond, wait for (or do) the reading

    def _pause_s(self, seconds: float) -> None:
        raise NotImplementedError  # VehicleLink's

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
        """SET_POSITION_TARGET_LOCAL_NED in the autopilot's body frame, velocity + zero yaw rate.

        Body frames rotate by the heading only: x forward, y right, z down (m/s). PX4 gets
        MAV_FRAME_BODY_NED, ArduPilot MAV_FRAME_BODY_OFFSET_NED (the same axes).
        """
        autopilot = self._flown()
        self.send_velocity(velocity_body_m_s, frame=autopilot.setpoint_frame)

    def send_velocity(self, velocity_m_s: Sequence[float], *, frame: int) -> None:
        """A velocity setpoint in `frame` (one the autopilot accepts, else VehicleError naming it)."""
        vx, vy, vz = (float(v) for v in velocity_m_s)
        if not all(math.isfinite(v) for v in (vx, vy, vz)):
            raise VehicleError(f"{self.name}: refusing a non-finite velocity ({vx}, {vy}, {vz})")
        autopilot = self._flown()
        if frame not in autopilot.accepted_frames:
            accepted = ", ".join(frame_name(f) for f in sorted(autopilot.accepted_frames))
            raise VehicleError(
                f"{self.name}: {autopilot.label} does not take velocity setpoints in"
                f" {frame_name(frame)} ({frame}); it accepts {accepted}"
                + (" (any other frame makes it stop)" if autopilot.takeoff_by_command else "")
            )
        system, component = self._target()
        boot_ms = int(self._local.time_boot_ms) if self._local is not None else 0
        conn = self._conn
        if conn is None:
            return
        with self._send_lock:
            send_velocity_target(
                conn.mav, system, component, (vx, vy, vz),
                frame=frame, type_mask=autopilot.setpoint_mask, time_boot_ms=boot_ms,
            )
            self.setpoints_sent += 1
            self._last_setpoint = (system, component, (vx, vy, vz), frame, autopilot.setpoint_mask, boot_ms)

    setpoints_sent = 0  # SET_POSITION_TARGET_LOCAL_NED sent (velocity setpoints and ticks)
    _last_setpoint: tuple | None = None

    def resend_setpoint(self) -> None:
        """The last setpoint or tick again, unchanged (lockstep: after a lost datagram)."""
        last, conn = self._last_setpoint, self._conn
        if last is None or conn is None:
            return
        system, component, velocity, frame, mask, boot_ms = last
        with self._send_lock:
            send_velocity_target(conn.mav, system, component, velocity, frame=frame, type_mask=mask,
                                 time_boot_ms=boot_ms)

    def send_tick(self, time_boot_ms: int) -> None:
        """A lockstep plant's bare tick: a setpoint that ignores every field (TICK_MASK of
        sitl_plant.lockstep), stamped with the sim instant it closes; nothing is applied."""
        system, component = self._target()
        conn = self._conn
        if conn is None:
            return
        with self._send_lock:
            send_velocity_target(
                conn.mav, system, component, (0.0, 0.0, 0.0),
                frame=MAV_FRAME_LOCAL_NED, type_mask=LOCKSTEP_TICK_MASK, time_boot_ms=int(time_boot_ms),
            )
            self.setpoints_sent += 1
            self._last_setpoint = (
                system, component, (0.0, 0.0, 0.0), MAV_FRAME_LOCAL_NED, LOCKSTEP_TICK_MASK, int(time_boot_ms)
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
                        if result == _IN_PROGRESS:
                            baseline = got[2]
                            deadline = time.monotonic() + in_progress_timeout_s
                        elif result == _ACCEPTED:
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
                    self._wait(min(left, 0.05))
        raise VehicleError(
            f"{self.name} did not acknowledge {command_name(command)} "
            f"({retries + 1} attempts, {timeout_s:g} s each; heartbeat age {self.heartbeat_age_s():.1f} s)",
            command=command,
        )

    def request_message(self, message_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE, fire and forget (the message itself is the answer)."""
        system, component = self._target()
        self._send(
            "command_long_send", system, component, CMD_REQUEST_MESSAGE, 0,
            float(message_id), 0, 0, 0, 0, 0, 0,
        )

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL, fire and forget: message_id every 1/rate_hz s (rate_hz
        <= 0: off). PX4 and ArduPilot honour it; a vehicle that does not keeps its own rates."""
        system, component = self._target()
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        self._send(
            "command_long_send", system, component, CMD_SET_MESSAGE_INTERVAL, 0,
            float(message_id), float(interval_us), 0, 0, 0, 0, 0,
        )

    def stream_for_control(self, rate_hz: float) -> None:
        """Ask the vehicle for what the link uses, at the rate it uses it (PX4's onboard link
        streams far more by default): LOCAL_POSITION_NED (the state) and ATTITUDE (the yaw) at
        the control rate, GLOBAL_POSITION_INT (the fallback and the origin check) at 1 Hz."""
        for message_id, hz in ((_MSG_ID_LOCAL_POSITION_NED, rate_hz), (_MSG_ID_ATTITUDE, rate_hz),
                               (_MSG_ID_GLOBAL_POSITION_INT, 1.0)):
            self.set_message_interval(message_id, hz)

    def request_origin(self) -> None:
        if self._origin.reported is None:
            self.request_message(_MSG_ID_HOME_POSITION)

    def arm(self, **kw: Any) -> None:
        self.command_long(CMD_COMPONENT_ARM_DISARM, [1.0], **kw)

    def disarm(self, **kw: Any) -> None:
        self.command_long(CMD_COMPONENT_ARM_DISARM, [0.0], **kw)

    def set_mode(self, custom_mode: int, **kw: Any) -> None:
        """MAV_CMD_DO_SET_MODE with a custom mode of the vehicle's autopilot."""
        params = self._flown().set_mode_params(custom_mode)
        self.command_long(CMD_DO_SET_MODE, list(params), **kw)

    def set_mode_offboard(self, **kw: Any) -> None:
        """Switch to the setpoint mode: OFFBOARD (PX4 refuses unless setpoints stream) or GUIDED."""
        self.set_mode(self._flown().setpoint_mode, **kw)

    def start_offboard(self, stream_s: float = 1.0, rate_hz: float = 20.0) -> None:
        """Stream zero velocity setpoints for stream_s, then switch to the setpoint mode (blocking).

        ArduPilot takes GUIDED first (it ignores setpoints in any other mode), then the stream.
        """
        autopilot = self._flown()
        if not autopilot.stream_before_switch:
            self.set_mode_offboard()
        end = time.monotonic() + stream_s
        while time.monotonic() < end:
            self.send_velocity_body((0.0, 0.0, 0.0))
            self._pause_s(1.0 / rate_hz)
        self.send_velocity_body((0.0, 0.0, 0.0))
        if autopilot.stream_before_switch:
            self.set_mode_offboard()

    def takeoff(self, altitude_m: float, **kw: Any) -> None:
        """MAV_CMD_NAV_TAKEOFF to altitude_m above home (ArduPilot: armed, in GUIDED)."""
        if self._flown().takeoff_by_command:
            alt = float(altitude_m)  # ArduCopter: param7 is metres above home
        else:
            origin = self.origin  # PX4: param7 is AMSL
            alt = float(origin.alt_m) + float(altitude_m) if origin is not None else math.nan
        self.command_long(CMD_NAV_TAKEOFF, [0, 0, 0, math.nan, math.nan, math.nan, alt], **kw)

    def hold(self, **kw: Any) -> None:
        """Stop and keep the position: PX4 Hold (AUTO.LOITER), ArduPilot BRAKE."""
        self.set_mode(self._flown().hold_mode, **kw)

    def land(self, **kw: Any) -> None:
        """MAV_CMD_NAV_LAND at the current position."""
        self.command_long(CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan], **kw)
