"""The plant's flight modes and how PX4 numbers them (the numbers come from swarm.mavlink.px4).

`Mode` is what a simulated vehicle does (hold, follow setpoints, climb, descend, return); the
tables here map it to PX4's custom_mode and back (ArduPilot vehicles: sitl_plant.arducopter).
"""

from __future__ import annotations

from enum import IntEnum

from swarm.mavlink import conventions, px4

__all__ = [
    "Mode",
    "PX4_MODES",
    "MODE_OF_MAIN_SUB",
    "BASE_FLAGS",
    "custom_mode_of",
    "MAV_RESULT",
    "SETPOINT_MASKS",
]

# Mode numbers, masks and frames come from the MAVLink room (swarm.mavlink.conventions, .px4):
# the bridge and the plant share one table.
MAV_RESULT = conventions.MAV_RESULT
SETPOINT_MASKS = conventions.VELOCITY_SETPOINT_MASKS


class Mode(IntEnum):
    HOLD = 0  # AUTO LOITER: the failsafe and default mode
    OFFBOARD = 1
    TAKEOFF = 2
    LAND = 3
    POSCTL = 4  # without sticks it holds like LOITER
    RTL = 5  # fly home at the current altitude, then land (ArduPilot vehicles)


# (main mode, sub mode) of the PX4 custom mode.
PX4_MODES: dict[Mode, tuple[int, int]] = {
    Mode.HOLD: px4.main_sub(px4.HOLD),
    Mode.OFFBOARD: px4.main_sub(px4.OFFBOARD),
    Mode.TAKEOFF: px4.main_sub(px4.TAKEOFF),
    Mode.LAND: px4.main_sub(px4.LAND),
    Mode.POSCTL: px4.main_sub(px4.POSCTL),
}
MODE_OF_MAIN_SUB = {v: k for k, v in PX4_MODES.items()}
# HEARTBEAT base_mode flags besides custom/armed, as PX4 reports them per mode.
BASE_FLAGS = {
    Mode.HOLD: 4 | 8 | 16,  # auto | guided | stabilize
    Mode.TAKEOFF: 4 | 8 | 16,
    Mode.LAND: 4 | 8 | 16,
    Mode.OFFBOARD: 4 | 8 | 16,
    Mode.POSCTL: 64 | 16 | 8,  # manual input | stabilize | guided
    Mode.RTL: 4 | 8 | 16,
}


def custom_mode_of(mode: Mode) -> int:
    return px4.custom_mode(*PX4_MODES[mode])
