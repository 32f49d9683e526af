"""The vehicles' parameters (PX4 names and encoding) and the plant-wide settings behind them."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from swarm.clock import NS_PER_S
from swarm.geo import Geodetic

__all__ = ["FleetParams", "PARAM_NAMES", "REAL32", "INT32", "param_table", "ParamsMixin"]

REAL32 = 9
INT32 = 6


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


def _param_wire_value(ptype: int, value: float) -> float:
    # PX4 encodes integer parameters bytewise in the float field.
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def _param_from_wire(ptype: int, wire_value: float) -> float:
    if ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])
    return float(wire_value)


class ParamsMixin:
    """PARAM_REQUEST_READ / _LIST / PARAM_SET of the Fleet (its per-vehicle tables)."""

    params: FleetParams
    params_table: list[dict[str, tuple[int, float]]]
    takeoff_alt_param: np.ndarray
    loss_ns: np.ndarray
    max_speed: np.ndarray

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
                "param_value": _param_wire_value(ptype, value),
                "param_type": ptype,
                "param_count": len(table),
                "param_index": PARAM_NAMES.index(name),
            },
        )

    def param_by_index(self, i: int, index: int) -> tuple[str, dict[str, Any]] | None:
        if 0 <= index < len(PARAM_NAMES):
            return self.param_value(i, PARAM_NAMES[index])
        return None

    def param_set(self, i: int, name: str, wire_value: float) -> tuple[str, dict[str, Any]] | None:
        table = self.params_table[i]
        entry = table.get(name)
        if entry is None:
            return None
        ptype = entry[0]
        value = _param_from_wire(ptype, wire_value)
        if not math.isfinite(value):
            return self.param_value(i, name)  # refused: echo the value in force
        if name in ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "SYS_AUTOSTART", "COM_OBL_RC_ACT"):
            return self.param_value(i, name)  # read-only here
        table[name] = (ptype, value)
        if name == "MIS_TAKEOFF_ALT":
            self.takeoff_alt_param[i] = value
        elif name == "COM_OF_LOSS_T":
            self.loss_ns[i] = int(max(value, 0.0) * NS_PER_S)
        elif name == "MPC_XY_VEL_MAX" and self.params.max_speed_m_s > 0:
            self.max_speed[i] = max(value, 0.0)
        return self.param_value(i, name)
