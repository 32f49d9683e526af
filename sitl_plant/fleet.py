"""The simulated vehicles: vectorized kinematics and a PX4-like autopilot for each vehicle.

Pure logic without I/O: every call takes the time (`now_ns`, from the plant's Clock), so tests
drive it with a ManualClock. Positions are kept in the world NED frame (metres, origin at the
geodetic world origin, ground level); each vehicle's home is its initial ground position, and
its LOCAL_POSITION_NED is relative to that home, as on PX4. Homes are snapped (by < 1 cm) onto
the 1e-7 degree grid of HOME_POSITION, so that message is exact.

Kinematics, per integration step dt (all vehicles at once):
    v_cmd  = mode-dependent command (offboard setpoint, climb, descent, or 0), speed-limited
    v      = v_cmd + (v - v_cmd) exp(-dt/tau)            (tau = 0: v = v_cmd)
    p     += v_cmd dt + (v_old - v_cmd) tau (1 - exp(-dt/tau))    (exact for a constant v_cmd)
so with tau = 0 it is the single integrator p' = v of the paper, integrated exactly.

Each vehicle is a PX4 or an ArduPilot Copter (`autopilots`; ArduCopter's behaviour is in
sitl_plant.arducopter). PX4 behaviour follows PX4 conventions: custom_mode = main << 16 | sub << 24; offboard
needs a setpoint stream before the switch and falls back to hold (AUTO LOITER) when setpoints
stop for COM_OF_LOSS_T; takeoff climbs at MPC_TKO_SPEED to MIS_TAKEOFF_ALT (or the AMSL altitude
of the command) then holds; land descends at MPC_LAND_SPEED and disarms COM_DISARM_LAND after
touchdown.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl_plant import arducopter
from sitl_plant.modes import (
    MAV_RESULT,
    MODE_OF_MAIN_SUB,
    PX4_MODES,
    SETPOINT_MASKS,
    Mode,
    custom_mode_of,
)
from sitl_plant.params import (
    PARAM_NAMES,
    FleetParams,
    ParamsMixin,
    ardupilot_param_table,
    param_table,
)
from sitl_plant.reports import ReportsMixin
from swarm.clock import NS_PER_S
from swarm.errors import VehicleError
from swarm.geo import Geodetic, geodetic_to_ned, ned_to_geodetic
from swarm.mavlink import ardupilot, px4
from swarm.mavlink.conventions import (
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_NAV_LAND,
    CMD_NAV_TAKEOFF,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_SET_MESSAGE_INTERVAL,
    FORCE_DISARM_MAGIC,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    MODE_FLAG_CUSTOM,
)

__all__ = [
    "Mode",
    "PX4_MODES",
    "custom_mode_of",
    "FleetParams",
    "CommandIn",
    "Reply",
    "Fleet",
    "PARAM_NAMES",
    "MAV_RESULT",
    "SETPOINT_MASKS",
]

# The messages the plant streams (LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE).
STREAMED_MESSAGE_IDS = (32, 33, 30)

# --- inputs and outputs ----------------------------------------------------------------------


@dataclass(frozen=True)
class CommandIn:
    """A COMMAND_LONG or COMMAND_INT, normalised (x, y of COMMAND_INT as params 5 and 6)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    target_system: int
    target_component: int
    source_system: int
    source_component: int
    is_int: bool = False


@dataclass
class Reply:
    """What the autopilot answers: messages (name, fields) to send back to the requester."""

    messages: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


def _snap_to_mavlink_grid(origin: Geodetic, ground_ned_m: np.ndarray) -> np.ndarray:
    """Move each home (by < 1 cm) onto the 1e-7 degree / 1 mm grid of HOME_POSITION.

    Then HOME_POSITION is exact, and a client that places LOCAL_POSITION_NED (float metres) on
    its home gets its geodetic position without the ~1 cm quantization of GLOBAL_POSITION_INT.
    """
    g = ned_to_geodetic(origin, ground_ned_m)
    lat = np.rint(np.atleast_1d(g.lat_deg) * 1e7) / 1e7
    lon = np.rint(np.atleast_1d(g.lon_deg) * 1e7) / 1e7
    alt = np.rint(np.atleast_1d(g.alt_m) * 1e3) / 1e3
    return geodetic_to_ned(origin, lat, lon, alt).reshape(-1, 3)


def _wrap_pi(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class Fleet(ParamsMixin, ReportsMixin):
    """State and autopilot of N vehicles (system ids 1..N, index = id - 1)."""

    def __init__(
        self,
        ground_ned_m: np.ndarray,
        headings_rad: np.ndarray,
        params: FleetParams,
        boot_ns: int,
        autopilots: Sequence[str] | None = None,
    ) -> None:
        """autopilots: per vehicle "px4" (default) or "ardupilot" (sitl_plant.arducopter)."""
        ground = _snap_to_mavlink_grid(params.origin, np.asarray(ground_ned_m, dtype=float).reshape(-1, 3))
        n = ground.shape[0]
        self.n = n
        self.params = params
        self.boot_ns = boot_ns
        self.home_ned = ground.copy()
        self.pos = ground.copy()
        self.vel = np.zeros((n, 3))
        self.yaw = _wrap_pi(np.asarray(headings_rad, dtype=float).reshape(n))
        self.yaw_rate = np.zeros(n)
        self.armed = np.zeros(n, dtype=bool)
        self.mode = np.full(n, int(Mode.HOLD), dtype=np.int64)
        self.sp_vel = np.zeros((n, 3))
        self.sp_yaw = np.full(n, np.nan)
        self.sp_yaw_rate = np.zeros(n)
        self.sp_ns = np.full(n, np.iinfo(np.int64).min // 2, dtype=np.int64)
        self.takeoff_alt = np.zeros(n)  # target altitude above home during TAKEOFF
        self.touchdown_ns = np.full(n, -1, dtype=np.int64)
        names = list(autopilots) if autopilots is not None else ["px4"] * n
        if len(names) != n or any(a not in ("px4", "ardupilot") for a in names):
            raise VehicleError(f"autopilots {names!r}: expected px4 or ardupilot for each of {n} vehicles")
        self.autopilots = tuple(names)
        self.ardupilot = np.array([a == "ardupilot" for a in names], dtype=bool)
        self.ap_mode = np.full(n, ardupilot.STABILIZE, dtype=np.int64)  # ArduCopter's mode number
        self.sp_active = np.zeros(n, dtype=bool)  # ArduPilot: velocity control running
        self.ground_since_ns = np.full(n, boot_ns, dtype=np.int64)  # ArduPilot: for DISARM_DELAY
        self.params_table = [
            ardupilot_param_table(params, i + 1) if self.ardupilot[i] else param_table(params, i + 1)
            for i in range(n)
        ]
        self.loss_ns = np.where(
            self.ardupilot, int(params.guided_timeout_s * NS_PER_S), int(params.offboard_loss_s * NS_PER_S)
        ).astype(np.int64)
        self.takeoff_alt_param = np.full(n, params.takeoff_alt_m)
        self.max_speed = np.full(n, params.max_speed_m_s)
        # MAV_CMD_SET_MESSAGE_INTERVAL of the streamed messages, per message id and vehicle:
        # 0 = the plant's telemetry rate, -1 = off, > 0 = this interval (ns), next due at msg_due_ns.
        self.msg_interval_ns = {m: np.zeros(n, dtype=np.int64) for m in STREAMED_MESSAGE_IDS}
        self.msg_due_ns = {m: np.zeros(n, dtype=np.int64) for m in STREAMED_MESSAGE_IDS}
        self.msg_interval_explicit = np.zeros(n, dtype=bool)  # any of them set for the vehicle
        home_geo = ned_to_geodetic(params.origin, self.home_ned)
        self.home_geo = Geodetic(
            np.atleast_1d(home_geo.lat_deg), np.atleast_1d(home_geo.lon_deg), np.atleast_1d(home_geo.alt_m)
        )
        self.counters: dict[str, int] = {}
        self.events: list[str] = []  # human-readable transitions, drained by the plant's log

    # --- helpers -------------------------------------------------------------------------
    def _count(self, what: str, k: int = 1) -> None:
        self.counters[what] = self.counters.get(what, 0) + k

    def _event(self, i: int, text: str) -> None:
        self.events.append(f"vehicle {i + 1}: {text}")

    def altitude_m(self) -> np.ndarray:
        """Height above home (m, up positive) of every vehicle."""
        return self.home_ned[:, 2] - self.pos[:, 2]

    def time_boot_ms(self, now_ns: int) -> int:
        return ((now_ns - self.boot_ns) // 1_000_000) & 0xFFFFFFFF

    def landed_state(self) -> np.ndarray:
        alt = self.altitude_m()
        state = np.full(self.n, LANDED_ON_GROUND, dtype=np.int64)
        airborne = self.armed & (alt > 0.05)
        state[airborne] = LANDED_IN_AIR
        state[airborne & (self.mode == Mode.TAKEOFF)] = LANDED_TAKEOFF
        state[airborne & (self.mode == Mode.LAND)] = LANDED_LANDING
        return state

    # --- kinematics ----------------------------------------------------------------------
    def step(self, dt_s: float) -> None:
        """Integrate every vehicle over dt_s from its current command."""
        armed = self.armed
        mode = self.mode
        vcmd = np.zeros((self.n, 3))
        alt = self.altitude_m()
        offboard = armed & (mode == Mode.OFFBOARD)
        # ArduCopter on the ground (land_complete) does not fly setpoints: it needs a take-off.
        flying = offboard & ~(self.ardupilot & (alt <= arducopter.GROUNDED_M))
        vcmd[flying] = self.sp_vel[flying]
        takeoff = armed & (mode == Mode.TAKEOFF)
        if takeoff.any():
            # Climb at the takeoff speed without overshooting the target altitude.
            remaining = np.maximum(self.takeoff_alt[takeoff] - alt[takeoff], 0.0)
            vcmd[takeoff, 2] = -np.minimum(self.params.takeoff_speed_m_s, remaining / dt_s)
        rtl = armed & (mode == Mode.RTL)
        if rtl.any():
            to_home = self.home_ned[rtl, :2] - self.pos[rtl, :2]
            dist = np.linalg.norm(to_home, axis=1)
            speed = np.minimum(self.params.rtl_speed_m_s, dist / dt_s)
            vcmd[rtl, :2] = to_home * (speed / np.maximum(dist, 1e-9))[:, None]
        land = armed & (mode == Mode.LAND)
        if land.any():
            vcmd[land, 2] = np.minimum(self.params.land_speed_m_s, np.maximum(alt[land], 0.0) / dt_s)
        limited = self.max_speed > 0
        if limited.any():
            speed = np.linalg.norm(vcmd, axis=1)
            over = limited & (speed > self.max_speed)
            if over.any():
                vcmd[over] *= (self.max_speed[over] / speed[over])[:, None]
        tau = self.params.tau_s
        if tau > 0:
            decay = math.exp(-dt_s / tau)
            self.pos += vcmd * dt_s + (self.vel - vcmd) * (tau * (1.0 - decay))
            self.vel = vcmd + (self.vel - vcmd) * decay
        else:
            self.pos += vcmd * dt_s
            self.vel = vcmd
        # The ground stops descents; a disarmed vehicle sits still on it.
        below = self.pos[:, 2] > self.home_ned[:, 2]
        if below.any():
            self.pos[below, 2] = self.home_ned[below, 2]
            self.vel[below, 2] = np.minimum(self.vel[below, 2], 0.0)
        disarmed = ~armed
        self.vel[disarmed] = 0.0
        # Yaw: offboard yaw setpoints slew at the auto yaw rate; yaw-rate setpoints apply as is.
        rate = np.zeros(self.n)
        if offboard.any():
            target = self.sp_yaw
            has_target = offboard & np.isfinite(target)
            rate[offboard] = self.sp_yaw_rate[offboard]
            if has_target.any():
                max_rate = math.radians(self.params.yaw_rate_max_deg_s)
                err = _wrap_pi(target[has_target] - self.yaw[has_target])
                rate[has_target] = np.clip(err / dt_s, -max_rate, max_rate)
        self.yaw_rate = rate
        self.yaw = _wrap_pi(self.yaw + rate * dt_s)

    def supervise(self, now_ns: int) -> list[int]:
        """Mode transitions driven by time and state: offboard loss, takeoff done, landing.

        Returns the indices of the vehicles whose mode or arming changed.
        """
        changed: list[int] = []
        alt = self.altitude_m()
        if self.ardupilot.any():
            arducopter.supervise(self, now_ns, alt, changed)
        px4 = ~self.ardupilot
        offboard = px4 & (self.mode == Mode.OFFBOARD)
        if offboard.any():
            lost = offboard & (now_ns - self.sp_ns > self.loss_ns)
            for i in np.flatnonzero(lost):
                self.mode[i] = Mode.HOLD
                changed.append(int(i))
                self._count("offboard_loss")
                self._event(int(i), "offboard setpoints lost: HOLD (failsafe)")
        takeoff = px4 & (self.mode == Mode.TAKEOFF)
        if takeoff.any():
            done = takeoff & self.armed & (alt >= self.takeoff_alt - 1e-3)
            for i in np.flatnonzero(done):
                self.mode[i] = Mode.HOLD
                changed.append(int(i))
                self._event(int(i), f"takeoff complete at {alt[i]:.2f} m: HOLD")
        land = (self.mode == Mode.LAND) & self.armed
        if not land.any():
            return changed
        on_ground = land & (alt <= 1e-3)
        for i in np.flatnonzero(on_ground & (self.touchdown_ns < 0)):
            self.touchdown_ns[i] = now_ns
            self._event(int(i), "touchdown")
        wait_ns = int(self.params.disarm_after_land_s * NS_PER_S)
        due = on_ground & (self.touchdown_ns >= 0) & (now_ns - self.touchdown_ns >= wait_ns)
        for i in np.flatnonzero(due):
            self.armed[i] = False
            self.touchdown_ns[i] = -1
            changed.append(int(i))
            self._event(int(i), "landed: disarmed")
        self.touchdown_ns[land & ~on_ground] = -1
        return changed

    # --- setpoints ------------------------------------------------------------------------
    def handle_setpoint(self, i: int, f: dict[str, Any], now_ns: int) -> str:
        """SET_POSITION_TARGET_LOCAL_NED for vehicle index i: '' if accepted, else the reason.

        A valid setpoint is stored and refreshes the stream whatever the mode (so a client can
        stream before switching to OFFBOARD, as PX4 requires); it moves the vehicle only when
        armed in OFFBOARD.
        """
        if self.ardupilot[i]:
            return arducopter.handle_setpoint(self, i, f, now_ns)
        if f["target_system"] != i + 1 or f["target_component"] not in (0, 1):
            return "wrong_target"
        frame = f["coordinate_frame"]
        if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
            return "frame"
        mask = f["type_mask"]
        if mask not in SETPOINT_MASKS:
            return "type_mask"
        vx, vy, vz = f["vx"], f["vy"], f["vz"]
        use_yaw = not mask & IGNORE_YAW
        use_rate = not mask & IGNORE_YAW_RATE
        values = [vx, vy, vz] + ([f["yaw"]] if use_yaw else []) + ([f["yaw_rate"]] if use_rate else [])
        if not all(math.isfinite(v) for v in values):
            return "nonfinite"
        if frame == MAV_FRAME_BODY_NED:
            # Body frame rotates by yaw only (PX4 converts at reception).
            c = math.cos(self.yaw[i])
            s = math.sin(self.yaw[i])
            vx, vy = c * vx - s * vy, s * vx + c * vy
        self.sp_vel[i] = (vx, vy, vz)
        self.sp_yaw[i] = f["yaw"] if use_yaw else math.nan
        self.sp_yaw_rate[i] = f["yaw_rate"] if use_rate and not use_yaw else 0.0
        self.sp_ns[i] = now_ns
        return ""

    def setpoint_fresh(self, i: int, now_ns: int) -> bool:
        return now_ns - int(self.sp_ns[i]) <= int(self.loss_ns[i])

    # --- commands -------------------------------------------------------------------------
    def handle_command(self, i: int, cmd: CommandIn, now_ns: int) -> tuple[int, Reply]:
        """Execute a command for vehicle index i; returns (MAV_RESULT, extra replies)."""
        reply = Reply()
        c = cmd.command
        p = cmd.params
        special = arducopter.handle_command(self, i, cmd, now_ns) if self.ardupilot[i] else None
        if special is not None:
            result = special
        elif c == CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(i, p[0], p[1])
        elif c == CMD_DO_SET_MODE:
            result = self._set_mode(i, p[0], p[1], p[2], now_ns)
        elif c == CMD_NAV_TAKEOFF:
            result = self._takeoff(i, p[6])
        elif c == CMD_NAV_LAND:
            result = self._enter(i, Mode.LAND)
        elif c == CMD_SET_MESSAGE_INTERVAL:
            result = self.set_message_interval(i, p[0], p[1], now_ns)
        elif c == CMD_REQUEST_MESSAGE:
            msg = self.message_on_request(i, int(p[0]), now_ns)
            if msg is None:
                result = MAV_RESULT["UNSUPPORTED"]
            else:
                result = MAV_RESULT["ACCEPTED"]
                reply.messages.append(msg)
        elif c == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = MAV_RESULT["ACCEPTED"]
            reply.messages.append(self.autopilot_version(i))
        else:
            result = MAV_RESULT["UNSUPPORTED"]
        return result, reply

    def set_message_interval(self, i: int, msg_id: float, interval_us: float, now_ns: int) -> int:
        """PX4's answer to MAV_CMD_SET_MESSAGE_INTERVAL: the streamed messages (LOCAL_POSITION_NED,
        GLOBAL_POSITION_INT, ATTITUDE) go out every interval_us (-1: off, 0: the default rate),
        the first at once; other messages keep their fixed rates (acknowledged all the same)."""
        m = int(msg_id)
        if m not in self.msg_interval_ns:
            return MAV_RESULT["ACCEPTED"]
        if not math.isfinite(interval_us) or (interval_us < 0 and interval_us != -1):
            return MAV_RESULT["DENIED"]
        interval_ns = -1 if interval_us == -1 else int(interval_us * 1000)
        self.msg_interval_ns[m][i] = interval_ns
        self.msg_due_ns[m][i] = now_ns
        self.msg_interval_explicit[i] = any(v[i] != 0 for v in self.msg_interval_ns.values())
        self._event(i, f"message {m} interval {interval_us:g} us")
        return MAV_RESULT["ACCEPTED"]

    def next_message_due_ns(self) -> int | None:
        """The earliest instant a message with a requested interval is due (None: none is)."""
        if not self.msg_interval_explicit.any():
            return None
        due = [
            self.msg_due_ns[m][(self.msg_interval_ns[m] > 0)] for m in STREAMED_MESSAGE_IDS
        ]
        due = [d.min() for d in due if d.size]
        return int(min(due)) if due else None

    def _arm_disarm(self, i: int, p1: float, p2: float) -> int:
        if p1 == 1.0:
            if not self.armed[i]:
                self.armed[i] = True
                self.touchdown_ns[i] = -1
                self._event(i, "armed")
            return MAV_RESULT["ACCEPTED"]
        if p1 != 0.0:
            return MAV_RESULT["DENIED"]
        if not self.armed[i]:
            return MAV_RESULT["ACCEPTED"]
        in_air = self.altitude_m()[i] > 0.1
        if in_air and int(p2) != FORCE_DISARM_MAGIC:
            return MAV_RESULT["DENIED"]
        self.armed[i] = False
        if in_air:  # forced disarm in the air: it falls
            self.pos[i, 2] = self.home_ned[i, 2]
            self._event(i, "force-disarmed in the air: dropped to the ground")
        else:
            self._event(i, "disarmed")
        self.vel[i] = 0.0
        return MAV_RESULT["ACCEPTED"]

    def _set_mode(self, i: int, base: float, main: float, sub: float, now_ns: int) -> int:
        if not math.isfinite(base) or not int(base) & MODE_FLAG_CUSTOM:
            return MAV_RESULT["UNSUPPORTED"]
        if not (math.isfinite(main) and math.isfinite(sub)):
            return MAV_RESULT["DENIED"]
        main_i, sub_i = int(main), int(sub)
        if main_i in (px4.MAIN_POSCTL, px4.MAIN_OFFBOARD):  # no sub modes
            sub_i = 0
        mode = MODE_OF_MAIN_SUB.get((main_i, sub_i))
        if mode is None:
            return MAV_RESULT["UNSUPPORTED"]
        if mode == Mode.OFFBOARD and self.mode[i] != Mode.OFFBOARD and not self.setpoint_fresh(i, now_ns):
            self._count("offboard_rejected")
            return MAV_RESULT["TEMPORARILY_REJECTED"]
        if mode == Mode.TAKEOFF:
            return self._takeoff(i, math.nan)
        return self._enter(i, mode)

    def _enter(self, i: int, mode: Mode) -> int:
        if self.mode[i] != mode:
            self.mode[i] = mode
            self._event(i, f"mode {mode.name}")
        return MAV_RESULT["ACCEPTED"]

    def _takeoff(self, i: int, alt_amsl_m: float) -> int:
        if not self.armed[i]:
            return MAV_RESULT["TEMPORARILY_REJECTED"]
        home_amsl = float(self.home_geo.alt_m[i])
        # PX4: param7 is an AMSL altitude; NaN (or one not above home) means MIS_TAKEOFF_ALT.
        if math.isfinite(alt_amsl_m) and alt_amsl_m > home_amsl + 0.5:
            target = alt_amsl_m - home_amsl
        else:
            target = float(self.takeoff_alt_param[i])
        self.takeoff_alt[i] = target
        if self.altitude_m()[i] >= target - 1e-3:
            return self._enter(i, Mode.HOLD)
        return self._enter(i, Mode.TAKEOFF)
