"""MAVLink conventions shared by every autopilot: ports, frames, type masks, ids and names.

Values are those of the `common` dialect, written out so that the plant's pure vehicle model
can use them without importing pymavlink. Autopilot-specific conventions (mode numbers, take-off
and hold procedures) live next door, one module per autopilot (`px4`, `ardupilot`).

Ports (the PX4 SITL offboard-API convention, also used for the ArduPilot personality of the
plant): vehicle i (MAV_SYS_ID i, component 1) sends to 14540+i-1 and listens on 14580+i-1; a
ground station listens on 14550.
"""

from __future__ import annotations

from swarm.errors import VehicleError

__all__ = [
    "DEFAULT_AGENT_PORT_BASE",
    "DEFAULT_PLANT_PORT_BASE",
    "DEFAULT_GCS_PORT",
    "LOCKSTEP_TICK_MASK",
    "default_connection",
    "default_out",
    "parse_out",
    "MAV_AUTOPILOT_GENERIC",
    "MAV_AUTOPILOT_ARDUPILOTMEGA",
    "MAV_AUTOPILOT_INVALID",
    "MAV_AUTOPILOT_PX4",
    "MAV_AUTOPILOT_NAMES",
    "MAV_TYPE_QUADROTOR",
    "MODE_FLAG_CUSTOM",
    "MODE_FLAG_SAFETY_ARMED",
    "MAV_FRAME_LOCAL_NED",
    "MAV_FRAME_LOCAL_OFFSET_NED",
    "MAV_FRAME_BODY_NED",
    "MAV_FRAME_BODY_OFFSET_NED",
    "FRAME_NAMES",
    "frame_name",
    "IGNORE_POSITION",
    "IGNORE_VELOCITY",
    "IGNORE_ACCELERATION",
    "FORCE_SETPOINT",
    "IGNORE_YAW",
    "IGNORE_YAW_RATE",
    "VELOCITY_MASK",
    "VELOCITY_YAW_RATE_MASK",
    "VELOCITY_SETPOINT_MASKS",
    "MAV_RESULT",
    "CMD_NAV_LAND",
    "CMD_NAV_TAKEOFF",
    "CMD_NAV_RETURN_TO_LAUNCH",
    "CMD_DO_SET_MODE",
    "CMD_COMPONENT_ARM_DISARM",
    "CMD_SET_MESSAGE_INTERVAL",
    "CMD_REQUEST_MESSAGE",
    "CMD_REQUEST_AUTOPILOT_CAPABILITIES",
    "FORCE_DISARM_MAGIC",
    "LANDED_ON_GROUND",
    "LANDED_IN_AIR",
    "LANDED_TAKEOFF",
    "LANDED_LANDING",
    "result_name",
    "command_name",
]

DEFAULT_AGENT_PORT_BASE = 14540
DEFAULT_PLANT_PORT_BASE = 14580
DEFAULT_GCS_PORT = 14550


def default_connection(agent_id: int, agent_port_base: int = DEFAULT_AGENT_PORT_BASE) -> str:
    """The offboard-API link of vehicle `agent_id`: where the vehicle sends its telemetry."""
    return f"udpin:0.0.0.0:{agent_port_base + agent_id - 1}"


def default_out(agent_id: int, plant_port_base: int = DEFAULT_PLANT_PORT_BASE) -> tuple[str, int]:
    """Where vehicle `agent_id` listens (PX4 SITL: 14580 + i - 1)."""
    return ("127.0.0.1", plant_port_base + agent_id - 1)


def parse_out(text: str) -> tuple[str, int]:
    """'HOST:PORT' (or 'udp:HOST:PORT') -> (host, port)."""
    body = text[4:] if text.startswith(("udp:", "udpout:")) else text
    body = body.split(":", 1)[1] if text.startswith("udpout:") else body
    host, sep, port = body.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise VehicleError(f"--mavlink-out {text!r}: expected HOST:PORT")
    return host, int(port)


# HEARTBEAT fields.
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_NAMES = {
    0: "MAV_AUTOPILOT_GENERIC",
    3: "MAV_AUTOPILOT_ARDUPILOTMEGA",
    8: "MAV_AUTOPILOT_INVALID",
    12: "MAV_AUTOPILOT_PX4",
}
MAV_TYPE_QUADROTOR = 2
MODE_FLAG_CUSTOM = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MODE_FLAG_SAFETY_ARMED = 128

# MAV_FRAME
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
FRAME_NAMES = {
    0: "MAV_FRAME_GLOBAL",
    1: "MAV_FRAME_LOCAL_NED",
    2: "MAV_FRAME_MISSION",
    3: "MAV_FRAME_GLOBAL_RELATIVE_ALT",
    4: "MAV_FRAME_LOCAL_ENU",
    5: "MAV_FRAME_GLOBAL_INT",
    6: "MAV_FRAME_GLOBAL_RELATIVE_ALT_INT",
    7: "MAV_FRAME_LOCAL_OFFSET_NED",
    8: "MAV_FRAME_BODY_NED",
    9: "MAV_FRAME_BODY_OFFSET_NED",
    10: "MAV_FRAME_GLOBAL_TERRAIN_ALT",
    11: "MAV_FRAME_GLOBAL_TERRAIN_ALT_INT",
    12: "MAV_FRAME_BODY_FRD",
    20: "MAV_FRAME_LOCAL_FRD",
    21: "MAV_FRAME_LOCAL_FLU",
}


def frame_name(frame: int) -> str:
    return FRAME_NAMES.get(int(frame), f"MAV_FRAME({int(frame)})")


# POSITION_TARGET_TYPEMASK: bits set = ignore.
IGNORE_POSITION = 0x007
IGNORE_VELOCITY = 0x038
IGNORE_ACCELERATION = 0x1C0
FORCE_SETPOINT = 0x200
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
# Velocity only (position, acceleration, yaw and yaw rate ignored).
VELOCITY_MASK = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE  # 3527
# Velocity and the yaw rate (commanded 0, so the heading stays where it is).
VELOCITY_YAW_RATE_MASK = IGNORE_POSITION | IGNORE_ACCELERATION | IGNORE_YAW  # 1479
# Velocity setpoints: position and acceleration ignored, velocity used; yaw and yaw rate each
# optional; the force bit is meaningless once acceleration is ignored. This covers 3527
# (velocity only), 1479 (velocity + yaw rate, MAVSDK set_velocity_body), 2503 (velocity + yaw,
# MAVSDK set_velocity_ned) and 455 (velocity + yaw + yaw rate; yaw wins, as on PX4).
VELOCITY_SETPOINT_MASKS = frozenset(
    IGNORE_POSITION | IGNORE_ACCELERATION | force | yaw
    for force in (0, FORCE_SETPOINT)
    for yaw in (0, IGNORE_YAW, IGNORE_YAW_RATE, IGNORE_YAW | IGNORE_YAW_RATE)
)

# A lockstep plant's bare tick (sitl_plant.lockstep): every field ignored, so nothing is applied;
# its time_boot_ms says which sim instant the sender is done with.
LOCKSTEP_TICK_MASK = IGNORE_POSITION | 0x38 | IGNORE_ACCELERATION | IGNORE_YAW | IGNORE_YAW_RATE  # 3583

MAV_RESULT = {
    "ACCEPTED": 0,
    "TEMPORARILY_REJECTED": 1,
    "DENIED": 2,
    "UNSUPPORTED": 3,
    "FAILED": 4,
    "IN_PROGRESS": 5,
}

# MAV_CMD
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
FORCE_DISARM_MAGIC = 21196  # param2 of ARM_DISARM: force (disarm in the air)

# MAV_LANDED_STATE
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4


def _enum_name(enum: str, value: int) -> str:
    # The dialect pymavlink's mavutil loads by default (common + ArduPilot's own commands);
    # names only: the hot paths never get here.
    from pymavlink.dialects.v20 import ardupilotmega

    entry = ardupilotmega.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}({value})"


def result_name(result: int) -> str:
    return _enum_name("MAV_RESULT", result)


def command_name(command: int) -> str:
    return _enum_name("MAV_CMD", command)
