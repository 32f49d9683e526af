"""PX4 conventions: custom-mode encoding, the modes the bridge and the plant use, parameters.

PX4 packs its mode into HEARTBEAT.custom_mode as main mode << 16 | sub mode << 24, and takes
MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main mode,
param3 = sub mode. OFFBOARD (main 6) accepts SET_POSITION_TARGET_LOCAL_NED once setpoints
stream (> 2 Hz, for ~1 s before the switch); when they stop for COM_OF_LOSS_T the vehicle
holds (AUTO.LOITER, "Hold" in QGroundControl).
"""

from __future__ import annotations

from swarm.mavlink.autopilot import Autopilot
from swarm.mavlink.conventions import (
    MAV_AUTOPILOT_PX4,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    MODE_FLAG_CUSTOM,
    VELOCITY_YAW_RATE_MASK,
)

__all__ = [
    "PX4",
    "Px4",
    "AUTOPILOT",
    "NAME",
    "MAIN_MODES",
    "AUTO_SUB_MODES",
    "MAIN_POSCTL",
    "MAIN_AUTO",
    "MAIN_OFFBOARD",
    "SUB_AUTO_TAKEOFF",
    "SUB_AUTO_LOITER",
    "SUB_AUTO_RTL",
    "SUB_AUTO_LAND",
    "custom_mode",
    "main_sub",
    "mode_name",
    "is_offboard",
    "OFFBOARD",
    "HOLD",
    "LAND",
    "TAKEOFF",
    "RTL",
    "POSCTL",
    "OFFBOARD_LOSS_PARAM",
]

AUTOPILOT = MAV_AUTOPILOT_PX4
NAME = "px4"

MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_OFFBOARD = 6
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6

# The setpoint timeout parameter (seconds): the bridge's staleness limits must stay below it.
OFFBOARD_LOSS_PARAM = "COM_OF_LOSS_T"


def custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 (main, sub) mode."""
    return (main << 16) | (sub << 24)


def main_sub(mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode: what MAV_CMD_DO_SET_MODE takes as param2, param3."""
    return (mode >> 16) & 0xFF, (mode >> 24) & 0xFF


OFFBOARD = custom_mode(MAIN_OFFBOARD)
HOLD = custom_mode(MAIN_AUTO, SUB_AUTO_LOITER)  # AUTO.LOITER ("Hold" in QGroundControl)
LAND = custom_mode(MAIN_AUTO, SUB_AUTO_LAND)  # AUTO.LAND
TAKEOFF = custom_mode(MAIN_AUTO, SUB_AUTO_TAKEOFF)  # AUTO.TAKEOFF
RTL = custom_mode(MAIN_AUTO, SUB_AUTO_RTL)  # AUTO.RTL
POSCTL = custom_mode(MAIN_POSCTL)


def mode_name(mode: int) -> str:
    main, sub = main_sub(mode)
    name = MAIN_MODES.get(main, f"MODE{main}")
    if main == MAIN_AUTO:
        name += "." + AUTO_SUB_MODES.get(sub, str(sub))
    return name


def is_offboard(mode: int) -> bool:
    return main_sub(mode)[0] == MAIN_OFFBOARD


class Px4(Autopilot):
    """PX4: OFFBOARD for setpoints (stream first), AUTO.LOITER to hold, climb by setpoints."""

    name = NAME
    label = "PX4"
    autopilot_id = AUTOPILOT
    setpoint_mode = OFFBOARD
    setpoint_mode_label = "OFFBOARD"
    hold_mode = HOLD
    land_mode = LAND
    setpoint_frame = MAV_FRAME_BODY_NED
    setpoint_mask = VELOCITY_YAW_RATE_MASK
    accepted_frames = frozenset((MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED))
    setpoint_timeout_param = OFFBOARD_LOSS_PARAM
    setpoint_timeout_s = 0.5  # what design.md asks COM_OF_LOSS_T to be
    setpoint_timeout_action = "holds (AUTO.LOITER)"
    stream_before_switch = True
    takeoff_by_command = False

    def mode_name(self, custom_mode: int) -> str:
        return mode_name(custom_mode)

    def in_setpoint_mode(self, custom_mode: int) -> bool:
        return is_offboard(custom_mode)

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        main, sub = main_sub(custom_mode)
        return float(MODE_FLAG_CUSTOM), float(main), float(sub)


PX4 = Px4()
