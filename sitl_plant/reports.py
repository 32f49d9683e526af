"""What a simulated vehicle reports: HEARTBEAT, AUTOPILOT_VERSION, HOME_POSITION and the 1 Hz
status messages, as (message name, fields) for the plant's codec (PX4's fields; ArduPilot
vehicles' HEARTBEAT and AUTOPILOT_VERSION from sitl_plant.arducopter)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sitl_plant import arducopter
from sitl_plant.modes import BASE_FLAGS, Mode, custom_mode_of
from swarm.geo import Geodetic, ned_to_geodetic
from swarm.mavlink.conventions import (
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    MODE_FLAG_CUSTOM,
    MODE_FLAG_SAFETY_ARMED,
)

__all__ = ["ReportsMixin"]


class ReportsMixin:
    """Message content of the Fleet's vehicles (index i = system id - 1)."""

    mode: np.ndarray
    armed: np.ndarray
    ardupilot: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    home_geo: Geodetic
    boot_ns: int
    params: Any  # FleetParams; landed_state() is the Fleet's

    def heartbeat(self, i: int) -> tuple[str, dict[str, Any]]:
        if self.ardupilot[i]:
            return arducopter.heartbeat(self, i)  # type: ignore[arg-type]
        mode = Mode(int(self.mode[i]))
        armed = bool(self.armed[i])
        return (
            "HEARTBEAT",
            {
                "type": MAV_TYPE_QUADROTOR,
                "autopilot": MAV_AUTOPILOT_PX4,
                "base_mode": MODE_FLAG_CUSTOM | BASE_FLAGS[mode] | (MODE_FLAG_SAFETY_ARMED if armed else 0),
                "custom_mode": custom_mode_of(mode),
                "system_status": 4 if armed else 3,  # ACTIVE / STANDBY
                "mavlink_version": 3,
            },
        )

    def autopilot_version(self, i: int) -> tuple[str, dict[str, Any]]:
        if self.ardupilot[i]:
            return arducopter.autopilot_version(self, i)  # type: ignore[arg-type]
        capabilities = (
            0x0008  # COMMAND_INT
            | 0x0080  # SET_POSITION_TARGET_LOCAL_NED
            | 0x1000  # PARAM_ENCODE_BYTEWISE
            | 0x2000  # MAVLINK2
        )
        return (
            "AUTOPILOT_VERSION",
            {
                "capabilities": capabilities,
                "flight_sw_version": (1 << 24) | (14 << 16) | (0 << 8) | 255,  # 1.14.0 official
                "middleware_sw_version": 0,
                "os_sw_version": 0,
                "board_version": 0,
                "vendor_id": 0,
                "product_id": 0,
                "uid": 0x5357_0000_0000_0000 | (i + 1),  # "SW" + vehicle id: unique per vehicle
            },
        )

    def home_position(self, i: int, now_ns: int) -> tuple[str, dict[str, Any]]:
        return (
            "HOME_POSITION",
            {
                "latitude": int(round(self.home_geo.lat_deg[i] * 1e7)),
                "longitude": int(round(self.home_geo.lon_deg[i] * 1e7)),
                "altitude": int(round(self.home_geo.alt_m[i] * 1000.0)),
                "x": 0.0,
                "y": 0.0,
                "z": 0.0,
                "q": (1.0, 0.0, 0.0, 0.0),
                "approach_x": 0.0,
                "approach_y": 0.0,
                "approach_z": 0.0,
                "time_usec": (now_ns - self.boot_ns) // 1000,
            },
        )

    def message_on_request(self, i: int, msgid: int, now_ns: int) -> tuple[str, dict[str, Any]] | None:
        """A message produced on MAV_CMD_REQUEST_MESSAGE, or None if this plant has none."""
        if msgid == 148:
            return self.autopilot_version(i)
        if msgid == 242:
            return self.home_position(i, now_ns)
        if msgid == 0:
            return self.heartbeat(i)
        slow = {m[0]: m for m in self.slow_messages(i, now_ns)}
        by_id = {1: "SYS_STATUS", 245: "EXTENDED_SYS_STATE", 24: "GPS_RAW_INT", 147: "BATTERY_STATUS"}
        name = by_id.get(msgid)
        return slow.get(name) if name else None

    def slow_messages(self, i: int, now_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """The 1 Hz status messages MAVSDK and ground stations look at for health."""
        sensors = (
            0x01 | 0x02 | 0x04 | 0x08  # gyro, accel, mag, baro
            | 0x20  # GPS
            | 0x400 | 0x800 | 0x1000 | 0x2000 | 0x4000  # rate, attitude, yaw, z, xy control
            | 0x8000  # motor outputs
            | 0x200000  # AHRS
            | 0x2000000  # battery
        )
        prearm = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK: health bit set = pre-arm checks pass
        geo = ned_to_geodetic(self.params.origin, self.pos[i])
        speed_cm_s = int(round(math.hypot(self.vel[i, 0], self.vel[i, 1]) * 100.0))
        cog = int(round(math.degrees(math.atan2(self.vel[i, 1], self.vel[i, 0])) % 360.0 * 100.0)) % 36000
        return [
            (
                "SYS_STATUS",
                {
                    "onboard_control_sensors_present": sensors | prearm,
                    "onboard_control_sensors_enabled": sensors | prearm,
                    "onboard_control_sensors_health": sensors | prearm,
                    "load": 200,
                    "voltage_battery": 16200,
                    "current_battery": -1,
                    "battery_remaining": 100,
                },
            ),
            ("EXTENDED_SYS_STATE", {"vtol_state": 0, "landed_state": int(self.landed_state()[i])}),
            (
                "GPS_RAW_INT",
                {
                    "time_usec": now_ns // 1000,
                    "fix_type": 3,
                    "lat": int(round(geo.lat_deg * 1e7)),
                    "lon": int(round(geo.lon_deg * 1e7)),
                    "alt": int(round(geo.alt_m * 1000.0)),
                    "eph": 80,
                    "epv": 120,
                    "vel": min(speed_cm_s, 65534),
                    "cog": cog if speed_cm_s > 0 else 65535,
                    "satellites_visible": 16,
                },
            ),
            (
                "BATTERY_STATUS",
                {
                    "id": 0,
                    "battery_function": 1,  # all flight systems
                    "type": 3,  # LIPO
                    "temperature": 32767,  # unknown
                    "voltages": [16200] + [65535] * 9,
                    "current_battery": -1,
                    "current_consumed": -1,
                    "energy_consumed": -1,
                    "battery_remaining": 100,
                },
            ),
        ]
