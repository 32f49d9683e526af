"""ArduPilot Copter conventions: flight modes, setpoints in GUIDED, take-off, GUID_TIMEOUT, params.

ArduCopter puts its flight mode number straight into HEARTBEAT.custom_mode and takes it as
param2 of MAV_CMD_DO_SET_MODE (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED). How a companion
computer flies it (ArduCopter/GCS_Mavlink.cpp, mode_guided.cpp):
- SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED (mode 4), silently ignored otherwise;
  frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED and BODY_OFFSET_NED (the body frames rotate by
  yaw only); any other frame, or an ill-formed mask, makes the vehicle stop (guided init);
- arming: MAV_CMD_COMPONENT_ARM_DISARM in a mode that allows it (GUIDED, LOITER, ...; not LAND,
  RTL, BRAKE), refused with MAV_RESULT_FAILED when a check fails;
- take-off: armed and landed in GUIDED, MAV_CMD_NAV_TAKEOFF with param7 = altitude above home
  (m); velocity setpoints on the ground do not lift it;
- hold: BRAKE (17) stops at once and holds; LOITER (5) holds too (needs no RC in SITL); LAND (9),
  RTL (6);
- GUID_TIMEOUT (s, default 3): when velocity setpoints stop for that long the vehicle stops
  and hovers, still in GUIDED (it does not change mode, unlike PX4's offboard loss);
- FS_GCS_ENABLE: the ground-station failsafe (RTL/LAND on lost GCS heartbeats; 0 = off);
  SYSID_THISMAV: the vehicle's MAVLink system id; parameters travel as C casts to float.
"""

from __future__ import annotations

from swarm.mavlink.autopilot import Autopilot
from swarm.mavlink.conventions import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    MODE_FLAG_CUSTOM,
    VELOCITY_YAW_RATE_MASK,
)

__all__ = [
    "ARDUCOPTER",
    "ArduCopter",
    "AUTOPILOT",
    "NAME",
    "COPTER_MODES",
    "STABILIZE",
    "ALT_HOLD",
    "AUTO",
    "GUIDED",
    "LOITER",
    "RTL",
    "LAND",
    "POSHOLD",
    "BRAKE",
    "ARMABLE_MODES",
    "TAKEOFF_MODES",
    "SETPOINT_FRAMES",
    "GUID_TIMEOUT_PARAM",
    "GUID_TIMEOUT_DEFAULT_S",
    "mode_name",
]

AUTOPILOT = MAV_AUTOPILOT_ARDUPILOTMEGA
NAME = "ardupilot"

COPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
}
STABILIZE = 0
ALT_HOLD = 2
AUTO = 3
GUIDED = 4
LOITER = 5
RTL = 6
LAND = 9
POSHOLD = 16
BRAKE = 17

# Modes ArduCopter arms in (Mode::allows_arming) and modes with a user take-off
# (Mode::has_user_takeoff), among those the plant simulates.
ARMABLE_MODES = frozenset((STABILIZE, ALT_HOLD, GUIDED, LOITER, POSHOLD))
TAKEOFF_MODES = frozenset((GUIDED, LOITER, ALT_HOLD, POSHOLD))
SETPOINT_FRAMES = frozenset(
    (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
)
GUID_TIMEOUT_PARAM = "GUID_TIMEOUT"
GUID_TIMEOUT_DEFAULT_S = 3.0


def mode_name(custom_mode: int) -> str:
    return COPTER_MODES.get(int(custom_mode), f"MODE{int(custom_mode)}")


class ArduCopter(Autopilot):
    """ArduPilot Copter: GUIDED for setpoints, NAV_TAKEOFF to climb, BRAKE to hold."""

    name = NAME
    label = "ArduPilot Copter"
    autopilot_id = AUTOPILOT
    setpoint_mode = GUIDED
    setpoint_mode_label = "GUIDED"
    hold_mode = BRAKE
    land_mode = LAND
    # BODY_OFFSET_NED: velocities relative to the vehicle's heading (ArduPilot's recommended
    # body frame for velocities; it rotates by yaw only, like BODY_NED).
    setpoint_frame = MAV_FRAME_BODY_OFFSET_NED
    # Velocity with a zero yaw rate (1479), not velocity only (3527): with yaw and yaw rate both
    # ignored ArduCopter yaws by WP_YAW_BEHAVIOR (default: nose into the direction of travel),
    # which would turn every agent's body frame while it flies.
    setpoint_mask = VELOCITY_YAW_RATE_MASK
    accepted_frames = SETPOINT_FRAMES
    setpoint_timeout_param = GUID_TIMEOUT_PARAM
    setpoint_timeout_s = GUID_TIMEOUT_DEFAULT_S
    setpoint_timeout_action = "stops and hovers in GUIDED"
    stream_before_switch = False
    takeoff_by_command = True

    def mode_name(self, custom_mode: int) -> str:
        return mode_name(custom_mode)

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        return float(MODE_FLAG_CUSTOM), float(custom_mode), 0.0


ARDUCOPTER = ArduCopter()
