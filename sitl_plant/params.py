"""The vehicles' parameters and the plant-wide settings behind them.

PX4 vehicles carry PX4 names and encode integer parameters bytewise in PARAM_VALUE's float;
ArduPilot vehicles carry ArduCopter names (SYSID_THISMAV, GUID_TIMEOUT, FS_GCS_ENABLE, ...) and
send every value as a C cast to float, as ArduPilot does.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.clock import NS_PER_S
from swarm.geo import Geodetic

__all__ = [
    "FleetParams",
    "PARAM_NAMES",
    "ARDUPILOT_PARAM_NAMES",
    "REAL32",
    "INT32",
    "INT16",
    "INT8",
    "param_table",
    "ardupilot_param_table",
    "ParamsMixin",
]

REAL32 = 9
INT32 = 6
INT16 = 4
INT8 = 2


@dataclass(frozen=True)
class FleetParams:
    """Plant-wide settings (per-vehicle copies live in the parameter tables)."""

    tau_s: float = 0.0
    max_speed_m_s: float = 0.0  # 0: no limit
    offboard_loss_s: float = 0.5
    takeoff_alt_m: float = 2.5
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.7
    yaw_rate_max_deg_s: float = 45.0
    disarm_after_land_s: float = 2.0
    guided_timeout_s: float = 3.0  # ArduPilot's GUID_TIMEOUT
    disarm_delay_s: float = 10.0  # ArduPilot's DISARM_DELAY: armed on the ground this long disarms
    rtl_speed_m_s: float = 5.0  # ArduPilot's WPNAV_SPEED for the way home
    origin: Geodetic = Geodetic(47.397742, 8.545594, 488.0)  # PX4 SITL's default home


def param_table(p: FleetParams, sysid: int) -> dict[str, tuple[int, float]]:
    # (type, value). PX4 names; MPC_XY_VEL_MAX is PX4's default 12 m/s when no limit is set.
    return {
        "MIS_TAKEOFF_ALT": (REAL32, p.takeoff_alt_m),
        "COM_OF_LOSS_T": (REAL32, p.offboard_loss_s),
        "MPC_XY_VEL_MAX": (REAL32, p.max_speed_m_s if p.max_speed_m_s > 0 else 12.0),
        "MPC_TKO_SPEED": (REAL32, p.takeoff_speed_m_s),
        "MPC_LAND_SPEED": (REAL32, p.land_speed_m_s),
        "MPC_YAWRAUTO_MAX": (REAL32, p.yaw_rate_max_deg_s),
        "COM_DISARM_LAND": (REAL32, p.disarm_after_land_s),
        "COM_OBL_RC_ACT": (INT32, 5),  # 5 = hold, what this plant does on offboard loss
        "MAV_SYS_ID": (INT32, sysid),
        "MAV_COMP_ID": (INT32, 1),
        "MAV_TYPE": (INT32, 2),
        "SYS_AUTOSTART": (INT32, 10015),
    }


PARAM_NAMES = tuple(param_table(FleetParams(), 1))


def ardupilot_param_table(p: FleetParams, sysid: int) -> dict[str, tuple[int, float]]:
    # (type, value), ArduCopter names and units (cm, cm/s); WPNAV_SPEED 1000 cm/s with no limit.
    return {
        "SYSID_THISMAV": (INT16, sysid),
        "SYSID_MYGCS": (INT16, 255),
        "GUID_TIMEOUT": (REAL32, p.guided_timeout_s),
        "FS_GCS_ENABLE": (INT8, 0),
        "WPNAV_SPEED": (REAL32, p.max_speed_m_s * 100.0 if p.max_speed_m_s > 0 else 1000.0),
        "WPNAV_SPEED_UP": (REAL32, p.takeoff_speed_m_s * 100.0),
        "LAND_SPEED": (INT16, round(p.land_speed_m_s * 100.0)),
        "PILOT_TKOFF_ALT": (REAL32, p.takeoff_alt_m * 100.0),
        "DISARM_DELAY": (INT8, p.disarm_delay_s),
        "RTL_SPEED": (INT16, round(p.rtl_speed_m_s * 100.0)),
        "ARMING_CHECK": (INT32, 1),
        "FRAME_CLASS": (INT8, 1),
    }


ARDUPILOT_PARAM_NAMES = tuple(ardupilot_param_table(FleetParams(), 1))
_READ_ONLY = frozenset(
    ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "SYS_AUTOSTART", "COM_OBL_RC_ACT", "SYSID_THISMAV", "FRAME_CLASS")
)


def _param_wire_value(ptype: int, value: float, bytewise: bool = True) -> float:
    # PX4 encodes integer parameters bytewise in the float field (ArduPilot casts).
    if bytewise and ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _param_from_wire(ptype: int, wire_value: float, bytewise: bool = True) -> float:
    if bytewise and ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


class ParamsMixin:
    """PARAM_REQUEST_READ / _LIST / PARAM_SET of the Fleet (its per-vehicle tables)."""

    params: FleetParams
    params_table: list[dict[str, tuple[int, float]]]
    takeoff_alt_param: np.ndarray
    loss_ns: np.ndarray
    max_speed: np.ndarray
    ardupilot: np.ndarray  # per vehicle: the ArduPilot personality

    def _param_names(self, i: int) -> tuple[str, ...]:
        return ARDUPILOT_PARAM_NAMES if self.ardupilot[i] else PARAM_NAMES

    def param_value(self, i: int, name: str) -> tuple[str, dict[str, Any]] | None:
        table = self.params_table[i]
        entry = table.get(name)
        if entry is None:
            return None
        ptype, value = entry
        return (
            "PARAM_VALUE",
            {
                "param_id": name.encode(),
                "param_value": _param_wire_value(ptype, value, bytewise=not self.ardupilot[i]),
                "param_type": ptype,
                "param_count": len(table),
                "param_index": self._param_names(i).index(name),
            },
        )

    def param_by_index(self, i: int, index: int) -> tuple[str, dict[str, Any]] | None:
        names = self._param_names(i)
        if 0 <= index < len(names):
            return self.param_value(i, names[index])
        return None

    def param_set(self, i: int, name: str, wire_value: float) -> tuple[str, dict[str, Any]] | None:
        table = self.params_table[i]
        entry = table.get(name)
        if entry is None:
            return None
        ptype = entry[0]
        value = _param_from_wire(ptype, wire_value, bytewise=not self.ardupilot[i])
        if not math.isfinite(value):
            return self.param_value(i, name)  # refused: echo the value in force
        if name in _READ_ONLY:
            return self.param_value(i, name)  # read-only here
        if ptype != REAL32:
            value = float(round(value))
        table[name] = (ptype, value)
        if name == "MIS_TAKEOFF_ALT":
            self.takeoff_alt_param[i] = value
        elif name == "PILOT_TKOFF_ALT":
            self.takeoff_alt_param[i] = value / 100.0
        elif name in ("COM_OF_LOSS_T", "GUID_TIMEOUT"):
            self.loss_ns[i] = int(max(value, 0.0) * NS_PER_S)
        elif name == "MPC_XY_VEL_MAX" and self.params.max_speed_m_s > 0:
            self.max_speed[i] = max(value, 0.0)
        elif name == "WPNAV_SPEED" and self.params.max_speed_m_s > 0:
            self.max_speed[i] = max(value, 0.0) / 100.0
        return self.param_value(i, name)
