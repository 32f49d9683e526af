"""What differs between autopilots when a companion computer flies them, behind one interface.

One `Autopilot` object per family (swarm.mavlink.px4.PX4, swarm.mavlink.ardupilot.ARDUCOPTER)
holds its mode numbers, how MAV_CMD_DO_SET_MODE encodes them, the setpoint frame and type
mask to use, how take-off works and what the vehicle does when setpoints stop. VehicleLink asks
it; the SITL plant uses the same modules for its vehicles.

    autopilot_named("auto" | "px4" | "ardupilot")   -> Autopilot | None (None: from HEARTBEAT)
    autopilot_of_heartbeat(msg.autopilot)            -> Autopilot (VehicleError if unsupported)
"""

from __future__ import annotations

from swarm.errors import VehicleError
from swarm.mavlink.conventions import (
    MAV_AUTOPILOT_NAMES,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    VELOCITY_YAW_RATE_MASK,
)

__all__ = ["Autopilot", "AUTOPILOT_CHOICES", "autopilot_named", "autopilot_of_heartbeat", "all_autopilots"]

AUTOPILOT_CHOICES = ("auto", "px4", "ardupilot")


class Autopilot:
    """How to fly one autopilot family. Subclasses set the attributes and the three mode methods."""

    name = ""  # "px4", "ardupilot": what --autopilot takes
    label = ""  # for messages: "PX4", "ArduPilot Copter"
    autopilot_id = -1  # HEARTBEAT.autopilot (MAV_AUTOPILOT_*)
    setpoint_mode = 0  # custom_mode that follows SET_POSITION_TARGET_LOCAL_NED
    setpoint_mode_label = ""  # "OFFBOARD", "GUIDED"
    hold_mode = 0  # stop and keep the position
    land_mode = 0
    setpoint_frame = MAV_FRAME_BODY_NED
    setpoint_mask = VELOCITY_YAW_RATE_MASK
    accepted_frames: frozenset[int] = frozenset((MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED))
    # The vehicle's setpoint timeout: its parameter and default (s), and what it does then.
    setpoint_timeout_param = ""
    setpoint_timeout_s = 0.0
    setpoint_timeout_action = ""
    # PX4 refuses OFFBOARD unless setpoints already stream; ArduPilot takes GUIDED first.
    stream_before_switch = False
    # ArduCopter climbs only on MAV_CMD_NAV_TAKEOFF in GUIDED (velocity setpoints on the ground
    # do not lift it); PX4 climbs on OFFBOARD velocity setpoints.
    takeoff_by_command = False

    def mode_name(self, custom_mode: int) -> str:
        raise NotImplementedError

    def in_setpoint_mode(self, custom_mode: int) -> bool:
        return custom_mode == self.setpoint_mode

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for this custom mode."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<Autopilot {self.name}>"


def all_autopilots() -> tuple[Autopilot, ...]:
    from swarm.mavlink.ardupilot import ARDUCOPTER
    from swarm.mavlink.px4 import PX4

    return (PX4, ARDUCOPTER)


def autopilot_named(name: str) -> Autopilot | None:
    """The autopilot --autopilot NAME names; None for "auto" (recognised from HEARTBEAT)."""
    if name == "auto":
        return None
    for autopilot in all_autopilots():
        if autopilot.name == name:
            return autopilot
    raise VehicleError(f"--autopilot {name!r}: expected one of {', '.join(AUTOPILOT_CHOICES)}")


def autopilot_of_heartbeat(autopilot_id: int) -> Autopilot:
    """The autopilot a HEARTBEAT's `autopilot` field announces."""
    for autopilot in all_autopilots():
        if autopilot.autopilot_id == autopilot_id:
            return autopilot
    name = MAV_AUTOPILOT_NAMES.get(autopilot_id, "unknown")
    raise VehicleError(
        f"HEARTBEAT autopilot {name} ({autopilot_id}) is not supported: the bridge flies PX4 (12)"
        " and ArduPilot (3)"
    )
