"""The ArduPilot Copter personality of a simulated vehicle: what ArduCopter SITL does on MAVLink.

Mode numbers, frames and parameters come from swarm.mavlink.ardupilot (the bridge's table).
Each function acts on vehicle index i of a Fleet (sitl_plant.fleet), whose `mode` array says
what the vehicle does (Mode: hold, follow setpoints, climb, descend, return) while `ap_mode`
holds the ArduCopter mode number it reports:
- boots in STABILIZE, disarmed; modes GUIDED, LOITER, BRAKE, POSHOLD, ALT_HOLD, STABILIZE, LAND,
  RTL are simulated (others: MAV_RESULT_FAILED, as set_mode fails on ArduCopter);
- arms only in GUIDED, LOITER, POSHOLD, ALT_HOLD, STABILIZE (FAILED in LAND, RTL, BRAKE);
  disarms in the air only with the force code 21196; an armed vehicle left on the ground
  disarms after DISARM_DELAY (except while taking off);
- MAV_CMD_NAV_TAKEOFF (param7 = metres above home) climbs when armed, landed and in GUIDED or
  another take-off mode; at the altitude it holds there, still in GUIDED;
- SET_POSITION_TARGET_LOCAL_NED only in GUIDED (ignored otherwise); frames LOCAL_NED,
  LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED (body frames rotate by yaw only); another frame or
  a non-finite velocity stops the vehicle (guided re-init: hold position); a velocity setpoint
  during the take-off climb starts velocity control (ends the climb); on the ground setpoints
  do not lift it;
- GUID_TIMEOUT: velocity control without a new setpoint for that long stops the vehicle (it
  hovers in GUIDED; no mode change);
- RTL flies home at RTL_SPEED at its altitude, then lands (reported mode stays RTL); LAND
  descends and disarms after touchdown.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl_plant.modes import MAV_RESULT, SETPOINT_MASKS, Mode
from swarm.clock import NS_PER_S
from swarm.mavlink import ardupilot
from swarm.mavlink.conventions import (
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    FORCE_DISARM_MAGIC,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_TYPE_QUADROTOR,
    MODE_FLAG_CUSTOM,
    MODE_FLAG_SAFETY_ARMED,
)

if TYPE_CHECKING:
    from sitl_plant.fleet import CommandIn, Fleet

__all__ = [
    "BEHAVIOUR",
    "GROUNDED_M",
    "enter_mode",
    "handle_command",
    "handle_setpoint",
    "stop",
    "supervise",
    "heartbeat",
    "autopilot_version",
]

# What each simulated ArduCopter mode does.
BEHAVIOUR = {
    ardupilot.STABILIZE: Mode.HOLD,
    ardupilot.ALT_HOLD: Mode.HOLD,
    ardupilot.LOITER: Mode.HOLD,
    ardupilot.POSHOLD: Mode.HOLD,
    ardupilot.BRAKE: Mode.HOLD,
    ardupilot.GUIDED: Mode.OFFBOARD,
    ardupilot.LAND: Mode.LAND,
    ardupilot.RTL: Mode.RTL,
}
# Modes HEARTBEAT flags MAV_MODE_FLAG_GUIDED_ENABLED in (GCS_MAVLINK_Copter::base_mode).
_GUIDED_FLAG_MODES = frozenset((3, 4, 5, 6, 7, 16, 17, 19, 21, 23))
_STABILIZE_FLAG = 16
_GUIDED_FLAG = 8
_MANUAL_INPUT_FLAG = 64
GROUNDED_M = 0.05  # at or below this height above home the vehicle is landed (land_complete)
_FAILED = MAV_RESULT["FAILED"]
_ACCEPTED = MAV_RESULT["ACCEPTED"]


def enter_mode(fleet: Fleet, i: int, number: int) -> int:
    """Switch vehicle i to ArduCopter mode `number`; MAV_RESULT."""
    behaviour = BEHAVIOUR.get(int(number))
    if behaviour is None:
        fleet._count("mode_refused")
        return _FAILED
    number = int(number)
    if number == ardupilot.GUIDED:
        stop(fleet, i, count=False)  # entering GUIDED holds the position until a setpoint
    if fleet.ap_mode[i] != number or fleet.mode[i] != behaviour:
        fleet.ap_mode[i] = number
        fleet.mode[i] = behaviour
        fleet._event(i, f"mode {ardupilot.mode_name(number)}")
    return _ACCEPTED


def stop(fleet: Fleet, i: int, *, count: bool = True) -> None:
    """Guided re-init: zero velocity, hold the position (ends a take-off climb)."""
    fleet.sp_vel[i] = 0.0
    fleet.sp_yaw[i] = math.nan
    fleet.sp_yaw_rate[i] = 0.0
    fleet.sp_active[i] = False
    if fleet.mode[i] == Mode.TAKEOFF:
        fleet.mode[i] = Mode.OFFBOARD
    if count:
        fleet._count("guided_stop")


def handle_setpoint(fleet: Fleet, i: int, f: dict[str, Any], now_ns: int) -> str:
    """SET_POSITION_TARGET_LOCAL_NED on an ArduCopter: '' if flown, else why not."""
    if f["target_system"] != i + 1 or f["target_component"] not in (0, 1):
        return "wrong_target"
    if fleet.ap_mode[i] != ardupilot.GUIDED:
        return "not_guided"  # ArduCopter ignores setpoints outside GUIDED
    frame = f["coordinate_frame"]
    if frame not in ardupilot.SETPOINT_FRAMES:
        stop(fleet, i)
        fleet._event(i, f"setpoint in unsupported frame {frame}: stopped")
        return "frame"
    mask = f["type_mask"]
    if mask not in SETPOINT_MASKS:
        return "type_mask"  # position/acceleration targets: not simulated
    vx, vy, vz = f["vx"], f["vy"], f["vz"]
    use_yaw = not mask & IGNORE_YAW
    use_rate = not mask & IGNORE_YAW_RATE
    values = [vx, vy, vz] + ([f["yaw"]] if use_yaw else []) + ([f["yaw_rate"]] if use_rate else [])
    if not all(math.isfinite(v) for v in values):
        stop(fleet, i)
        return "nonfinite"
    if frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
        c = math.cos(fleet.yaw[i])
        s = math.sin(fleet.yaw[i])
        vx, vy = c * vx - s * vy, s * vx + c * vy
    if fleet.mode[i] == Mode.TAKEOFF:
        fleet.mode[i] = Mode.OFFBOARD  # velocity control replaces the take-off climb
        fleet._event(i, "velocity setpoint during take-off: velocity control")
    fleet.sp_vel[i] = (vx, vy, vz)
    fleet.sp_yaw[i] = f["yaw"] if use_yaw else math.nan
    fleet.sp_yaw_rate[i] = f["yaw_rate"] if use_rate and not use_yaw else 0.0
    fleet.sp_ns[i] = now_ns
    fleet.sp_active[i] = True
    return ""


def handle_command(fleet: Fleet, i: int, cmd: CommandIn, now_ns: int) -> int | None:
    """The commands ArduCopter answers its own way; None: the common handling applies."""
    c = cmd.command
    p = cmd.params
    if c == CMD_COMPONENT_ARM_DISARM:
        return _arm_disarm(fleet, i, p[0], p[1], now_ns)
    if c == CMD_DO_SET_MODE:
        if not (math.isfinite(p[0]) and int(p[0]) & MODE_FLAG_CUSTOM and math.isfinite(p[1])):
            return _FAILED
        return enter_mode(fleet, i, int(p[1]))
    if c == CMD_NAV_TAKEOFF:
        return _takeoff(fleet, i, p[6])
    if c == CMD_NAV_LAND:
        return enter_mode(fleet, i, ardupilot.LAND)
    if c == CMD_NAV_RETURN_TO_LAUNCH:
        return enter_mode(fleet, i, ardupilot.RTL)
    return None


def _arm_disarm(fleet: Fleet, i: int, p1: float, p2: float, now_ns: int) -> int:
    if p1 == 1.0:
        if fleet.armed[i]:
            return _ACCEPTED
        if fleet.ap_mode[i] not in ardupilot.ARMABLE_MODES:
            fleet._count("arming_refused")
            fleet._event(i, f"arming refused in {ardupilot.mode_name(fleet.ap_mode[i])}")
            return _FAILED
        fleet.armed[i] = True
        fleet.touchdown_ns[i] = -1
        fleet.ground_since_ns[i] = now_ns
        fleet._event(i, "armed")
        return _ACCEPTED
    if p1 != 0.0:
        return _FAILED
    if not fleet.armed[i]:
        return _ACCEPTED
    in_air = fleet.altitude_m()[i] > GROUNDED_M
    if in_air and int(p2) != FORCE_DISARM_MAGIC:
        return _FAILED
    fleet.armed[i] = False
    if in_air:
        fleet.pos[i, 2] = fleet.home_ned[i, 2]
        fleet._event(i, "force-disarmed in the air: dropped to the ground")
    else:
        fleet._event(i, "disarmed")
    fleet.vel[i] = 0.0
    return _ACCEPTED


def _takeoff(fleet: Fleet, i: int, alt_m: float) -> int:
    # do_user_takeoff: armed, landed, a mode with a user take-off, a target above the vehicle.
    alt_now = float(fleet.altitude_m()[i])
    if (
        not fleet.armed[i]
        or alt_now > GROUNDED_M
        or fleet.ap_mode[i] not in ardupilot.TAKEOFF_MODES
        or not (math.isfinite(alt_m) and alt_m > alt_now + 0.1)
    ):
        fleet._count("takeoff_refused")
        return _FAILED
    stop(fleet, i, count=False)
    fleet.takeoff_alt[i] = float(alt_m)
    fleet.mode[i] = Mode.TAKEOFF
    fleet._event(i, f"take-off to {alt_m:g} m")
    return _ACCEPTED


def supervise(fleet: Fleet, now_ns: int, alt: np.ndarray, changed: list[int]) -> None:
    """ArduCopter's time-driven behaviour: GUID_TIMEOUT, take-off done, RTL home, auto-disarm."""
    ap = fleet.ardupilot
    timed_out = ap & fleet.sp_active & (now_ns - fleet.sp_ns > fleet.loss_ns)
    for i in np.flatnonzero(timed_out):
        stop(fleet, int(i), count=False)
        fleet._count("guided_timeout")
        fleet._event(int(i), "no setpoint for GUID_TIMEOUT: stopped (GUIDED)")
    takeoff = ap & (fleet.mode == Mode.TAKEOFF) & fleet.armed
    for i in np.flatnonzero(takeoff & (alt >= fleet.takeoff_alt - 1e-3)):
        fleet.mode[i] = BEHAVIOUR[int(fleet.ap_mode[i])]
        if fleet.mode[i] == Mode.OFFBOARD:
            stop(fleet, int(i), count=False)
        fleet._event(int(i), f"takeoff complete at {alt[i]:.2f} m")
    rtl = ap & (fleet.mode == Mode.RTL) & fleet.armed
    if rtl.any():
        home = np.linalg.norm(fleet.pos[:, :2] - fleet.home_ned[:, :2], axis=1)
        for i in np.flatnonzero(rtl & (home < 1e-3)):
            fleet.mode[i] = Mode.LAND  # ArduCopter's RTL land phase: still reports RTL
            fleet._event(int(i), "RTL: home reached, landing")
    grounded = ap & fleet.armed & (alt <= GROUNDED_M) & (fleet.mode != Mode.TAKEOFF) & (fleet.mode != Mode.LAND)
    fleet.ground_since_ns[ap & ~grounded] = now_ns
    wait_ns = int(fleet.params.disarm_delay_s * NS_PER_S)
    for i in np.flatnonzero(grounded & (now_ns - fleet.ground_since_ns >= wait_ns)):
        fleet.armed[i] = False
        changed.append(int(i))
        fleet._event(int(i), "armed on the ground for DISARM_DELAY: disarmed")


def heartbeat(fleet: Fleet, i: int) -> tuple[str, dict[str, Any]]:
    number = int(fleet.ap_mode[i])
    armed = bool(fleet.armed[i])
    base = _STABILIZE_FLAG | _MANUAL_INPUT_FLAG | MODE_FLAG_CUSTOM
    if number in _GUIDED_FLAG_MODES:
        base |= _GUIDED_FLAG
    if armed:
        base |= MODE_FLAG_SAFETY_ARMED
    landed = float(fleet.altitude_m()[i]) <= GROUNDED_M
    return (
        "HEARTBEAT",
        {
            "type": MAV_TYPE_QUADROTOR,
            "autopilot": MAV_AUTOPILOT_ARDUPILOTMEGA,
            "base_mode": base,
            "custom_mode": number,
            "system_status": 3 if landed else 4,  # STANDBY on the ground (land_complete), ACTIVE
            "mavlink_version": 3,
        },
    )


def autopilot_version(fleet: Fleet, i: int) -> tuple[str, dict[str, Any]]:
    capabilities = (
        0x0001  # MISSION_FLOAT
        | 0x0002  # PARAM_FLOAT
        | 0x0004  # MISSION_INT
        | 0x0008  # COMMAND_INT
        | 0x0080  # SET_POSITION_TARGET_LOCAL_NED
        | 0x0100  # SET_POSITION_TARGET_GLOBAL_INT
        | 0x0800  # FLIGHT_TERMINATION
        | 0x2000  # MAVLINK2
        | 0x20000  # PARAM_ENCODE_C_CAST
    )
    return (
        "AUTOPILOT_VERSION",
        {
            "capabilities": capabilities,
            "flight_sw_version": (4 << 24) | (5 << 16) | (7 << 8) | 255,  # Copter 4.5.7 official
            "middleware_sw_version": 0,
            "os_sw_version": 0,
            "board_version": 0,
            "vendor_id": 0,
            "product_id": 0,
            "uid": 0x4150_0000_0000_0000 | (i + 1),  # "AP" + vehicle id: unique per vehicle
        },
    )
