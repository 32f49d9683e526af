"""The plant's ArduPilot Copter personality, driven with a ManualClock (no processes, no sockets):
modes and the transitions ArduCopter allows, GUIDED-only setpoints, rejected frames stop the
vehicle, GUID_TIMEOUT, NAV_TAKEOFF, COMMAND_ACK results, HEARTBEAT fields, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_plant.fleet import CommandIn, Fleet, FleetParams, Mode
from sitl_plant.initial import grid_positions
from sitl_plant.plant import PlantOptions
from swarm.clock import NS_PER_S, ManualClock
from swarm.errors import VehicleError
from swarm.mavlink import ardupilot
from swarm.mavlink.conventions import MAV_RESULT

ACCEPTED, FAILED = MAV_RESULT["ACCEPTED"], MAV_RESULT["FAILED"]
ARM, SET_MODE, TAKEOFF, LAND, RTL = 400, 176, 22, 21, 20


def _fleet(autopilots: list[str], headings=None, **params) -> tuple[Fleet, ManualClock]:
    clock = ManualClock(1_000_000_000)
    n = len(autopilots)
    heads = np.zeros(n) if headings is None else np.asarray(headings, dtype=float)
    fleet = Fleet(grid_positions(n, 5.0), heads, FleetParams(**params), clock.now_ns(), autopilots)
    return fleet, clock


def _cmd(command, *params, target=1) -> CommandIn:
    p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
    return CommandIn(command=command, params=p, target_system=target, target_component=1, source_system=255, source_component=190)


def _sp(vx, vy, vz, frame=9, mask=1479, target=1) -> dict:
    return {
        "target_system": target, "target_component": 1, "coordinate_frame": frame, "type_mask": mask,
        "vx": vx, "vy": vy, "vz": vz, "yaw": 0.0, "yaw_rate": 0.0,
    }


def _run(fleet: Fleet, clock: ManualClock, seconds: float, dt=0.004, feed=None) -> None:
    for _ in range(int(round(seconds / dt))):
        clock.advance_ns(int(dt * NS_PER_S))
        if feed is not None:
            feed(clock.now_ns())
        fleet.step(dt)
        fleet.supervise(clock.now_ns())


def _result(fleet: Fleet, clock: ManualClock, command: int, *params, i: int = 0) -> int:
    return fleet.handle_command(i, _cmd(command, *params, target=i + 1), clock.now_ns())[0]


def _airborne_guided(fleet: Fleet, clock: ManualClock, alt_m: float = 3.0) -> None:
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.GUIDED) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == ACCEPTED
    assert _result(fleet, clock, TAKEOFF, 0, 0, 0, math.nan, 0, 0, alt_m) == ACCEPTED
    _run(fleet, clock, alt_m / fleet.params.takeoff_speed_m_s + 0.5)
    assert abs(fleet.altitude_m()[0] - alt_m) < 1e-9


def test_heartbeat_announces_arducopter_with_its_mode_number_and_flags():
    fleet, clock = _fleet(["px4", "ardupilot"])
    _, hb = fleet.heartbeat(1)
    assert hb["autopilot"] == 3 and hb["type"] == 2
    assert hb["custom_mode"] == ardupilot.STABILIZE  # boots in STABILIZE, disarmed
    assert hb["base_mode"] == 1 | 16 | 64 and hb["system_status"] == 3
    assert fleet.heartbeat(0)[1]["autopilot"] == 12  # the PX4 beside it is unchanged
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.GUIDED, i=1) == ACCEPTED
    assert _result(fleet, clock, ARM, 1, i=1) == ACCEPTED
    _, hb = fleet.heartbeat(1)
    assert hb["custom_mode"] == 4 and hb["base_mode"] == 1 | 8 | 16 | 64 | 128
    assert fleet.autopilot_version(1)[1]["capabilities"] & 0x20000  # PARAM_ENCODE_C_CAST


def test_arming_only_in_modes_that_allow_it_and_unknown_modes_fail():
    fleet, clock = _fleet(["ardupilot"])
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.LAND) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == FAILED and not fleet.armed[0]
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.BRAKE) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == FAILED
    assert _result(fleet, clock, SET_MODE, 1, 14) == FAILED  # FLIP: not simulated
    assert fleet.ap_mode[0] == ardupilot.BRAKE
    assert _result(fleet, clock, SET_MODE, 0, ardupilot.GUIDED) == FAILED  # no custom-mode flag
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.LOITER) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == ACCEPTED and fleet.armed[0]


def test_takeoff_in_guided_then_velocity_in_the_body_frame():
    yaw = math.radians(90.0)
    fleet, clock = _fleet(["ardupilot"], headings=[yaw])
    assert _result(fleet, clock, TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == FAILED  # disarmed
    _airborne_guided(fleet, clock)
    assert fleet.mode[0] == Mode.OFFBOARD and fleet.ap_mode[0] == ardupilot.GUIDED
    assert _result(fleet, clock, TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == FAILED  # already flying
    start = fleet.pos[0].copy()
    _run(fleet, clock, 1.0, feed=lambda now: fleet.handle_setpoint(0, _sp(1.0, 0, 0), now))
    assert np.allclose(fleet.pos[0] - start, [0.0, 1.0, 0.0], atol=1e-9)  # forward = east at 90 deg


def test_setpoints_outside_guided_are_ignored_and_on_the_ground_do_not_lift_it():
    fleet, clock = _fleet(["ardupilot"])
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.LOITER) == ACCEPTED
    assert fleet.handle_setpoint(0, _sp(1, 0, 0), clock.now_ns()) == "not_guided"
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.GUIDED) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == ACCEPTED
    _run(fleet, clock, 1.0, feed=lambda now: fleet.handle_setpoint(0, _sp(1, 0, -1), now))
    assert np.array_equal(fleet.pos[0], fleet.home_ned[0])  # no take-off, no flight


def test_a_frame_arducopter_rejects_stops_the_vehicle():
    fleet, clock = _fleet(["ardupilot"])
    _airborne_guided(fleet, clock)
    _run(fleet, clock, 0.5, feed=lambda now: fleet.handle_setpoint(0, _sp(2.0, 0, 0), now))
    assert fleet.vel[0, 0] == 2.0
    assert fleet.handle_setpoint(0, _sp(2.0, 0, 0, frame=0), clock.now_ns()) == "frame"  # GLOBAL
    _run(fleet, clock, 0.1)
    assert np.all(fleet.vel[0] == 0.0) and fleet.ap_mode[0] == ardupilot.GUIDED
    assert fleet.counters["guided_stop"] == 1
    for frame in (1, 7, 8, 9):
        assert fleet.handle_setpoint(0, _sp(1.0, 0, 0, frame=frame), clock.now_ns()) == ""
    assert fleet.handle_setpoint(0, _sp(math.nan, 0, 0), clock.now_ns()) == "nonfinite"
    assert np.all(fleet.sp_vel[0] == 0.0)


def test_guid_timeout_stops_without_a_mode_change_and_is_a_parameter():
    fleet, clock = _fleet(["ardupilot"])
    _airborne_guided(fleet, clock)
    assert fleet.handle_setpoint(0, _sp(1.0, 0, 0), clock.now_ns()) == ""
    _run(fleet, clock, 2.9)
    assert fleet.vel[0, 0] == 1.0
    _run(fleet, clock, 0.2)
    assert np.all(fleet.vel[0] == 0.0) and fleet.mode[0] == Mode.OFFBOARD
    assert fleet.ap_mode[0] == ardupilot.GUIDED and fleet.counters["guided_timeout"] == 1
    name, value = fleet.param_value(0, "GUID_TIMEOUT")
    assert name == "PARAM_VALUE" and value["param_value"] == 3.0
    fleet.param_set(0, "GUID_TIMEOUT", 0.5)
    assert fleet.loss_ns[0] == int(0.5 * NS_PER_S)
    assert fleet.param_value(0, "SYSID_THISMAV")[1]["param_value"] == 1.0  # C cast, not bytewise
    assert fleet.param_set(0, "SYSID_THISMAV", 7.0)[1]["param_value"] == 1.0  # read-only here


def test_brake_holds_land_disarms_rtl_returns_home():
    fleet, clock = _fleet(["ardupilot"])
    _airborne_guided(fleet, clock)
    _run(fleet, clock, 2.0, feed=lambda now: fleet.handle_setpoint(0, _sp(2.0, 0, 0, frame=1), now))
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.BRAKE) == ACCEPTED
    held = fleet.pos[0].copy()
    _run(fleet, clock, 1.0)
    assert np.array_equal(fleet.pos[0], held)
    assert _result(fleet, clock, ARM, 0) == FAILED  # disarm in the air: refused
    assert _result(fleet, clock, RTL) == ACCEPTED
    _run(fleet, clock, 1.0 + 4.0 / fleet.params.rtl_speed_m_s)
    assert np.allclose(fleet.pos[0, :2], fleet.home_ned[0, :2], atol=1e-6)
    assert fleet.mode[0] == Mode.LAND and fleet.ap_mode[0] == ardupilot.RTL
    _run(fleet, clock, 3.0 / fleet.params.land_speed_m_s + fleet.params.disarm_after_land_s + 0.5)
    assert not fleet.armed[0] and fleet.altitude_m()[0] == 0.0


def test_armed_on_the_ground_disarms_after_disarm_delay():
    fleet, clock = _fleet(["ardupilot"], disarm_delay_s=2.0)
    assert _result(fleet, clock, SET_MODE, 1, ardupilot.GUIDED) == ACCEPTED
    assert _result(fleet, clock, ARM, 1) == ACCEPTED
    _run(fleet, clock, 1.9)
    assert fleet.armed[0]
    _run(fleet, clock, 0.2)
    assert not fleet.armed[0]


def test_plant_config_takes_one_autopilot_or_one_per_vehicle():
    assert PlantOptions(vehicles=3, autopilot=("ardupilot",)).autopilots() == ("ardupilot",) * 3
    mixed = PlantOptions(vehicles=2, autopilot=("px4", "ardupilot"))
    assert mixed.autopilots() == ("px4", "ardupilot")
    with pytest.raises(VehicleError, match="one per vehicle"):
        PlantOptions(vehicles=3, autopilot=("px4", "ardupilot")).validate()
    with pytest.raises(VehicleError, match=r"'inav' \(vehicle 2\)"):
        PlantOptions(vehicles=2, autopilot=("px4", "inav")).validate()
