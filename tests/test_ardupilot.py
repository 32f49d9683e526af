"""The bridge with ArduPilot Copter: recognised from HEARTBEAT, flown in GUIDED (take-off by
command, body-frame velocities, BRAKE, LAND) against the plant's ArduPilot personality over
real UDP; a frame ArduCopter rejects stops the vehicle, and the bridge refuses it by name."""

from __future__ import annotations

import math
import os
import socket
import time

import numpy as np
import pytest
from support import PY, free_port_base, wait_for

os.environ.setdefault("MAVLINK20", "1")

from swarm.errors import VehicleError  # noqa: E402
from swarm.mavlink import ardupilot  # noqa: E402
from swarm.mavlink.autopilot import autopilot_named  # noqa: E402
from swarm.mavlink.conventions import default_connection, default_out  # noqa: E402
from swarm.mavlink.link import VehicleLink, mavlink  # noqa: E402
from swarm.mavlink.px4 import PX4  # noqa: E402


def _heartbeat(autopilot: int, custom_mode: int, sysid: int = 1) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, autopilot, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
        mavlink.MAV_STATE_STANDBY,
    ).pack(mav)


def _link_hearing(heartbeat: bytes, **kw) -> VehicleLink:
    port = free_port_base(1)
    link = VehicleLink(f"udpin:127.0.0.1:{port}", system_id=1, heartbeat_period_s=0, **kw).open()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(3):
            sender.sendto(heartbeat, ("127.0.0.1", port))
            time.sleep(0.05)
    finally:
        sender.close()
    return link


def test_the_link_recognises_arducopter_from_its_heartbeat_and_names_its_modes():
    assert autopilot_named("auto") is None and autopilot_named("px4") is PX4
    with _link_hearing(_heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ardupilot.GUIDED)) as link:
        link.wait_heartbeat(timeout_s=2)
        assert link.autopilot is ardupilot.ARDUCOPTER
        assert link.mode_name == "GUIDED" and link.in_offboard
    with _link_hearing(_heartbeat(mavlink.MAV_AUTOPILOT_PX4, PX4.hold_mode)) as link:
        link.wait_heartbeat(timeout_s=2)
        assert link.autopilot is PX4 and link.mode_name == "AUTO.LOITER" and not link.in_offboard


def test_a_vehicle_of_another_autopilot_than_named_is_a_clear_error():
    hb = _heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ardupilot.STABILIZE)
    with _link_hearing(hb, autopilot="px4") as link:
        with pytest.raises(VehicleError, match=r"announces ArduPilot Copter .*--autopilot px4"):
            link.wait_heartbeat(timeout_s=2)
    with _link_hearing(_heartbeat(mavlink.MAV_AUTOPILOT_GENERIC, 0)) as link:
        with pytest.raises(VehicleError, match=r"MAV_AUTOPILOT_GENERIC \(0\) is not supported"):
            link.wait_heartbeat(timeout_s=2)
    with pytest.raises(VehicleError, match="--autopilot 'inav'"):
        VehicleLink("udpin:127.0.0.1:1", autopilot="inav")


def test_the_bridge_refuses_a_frame_arducopter_rejects_naming_it():
    with _link_hearing(_heartbeat(mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, ardupilot.GUIDED)) as link:
        link.wait_heartbeat(timeout_s=2)
        with pytest.raises(VehicleError, match=r"ArduPilot Copter does not take velocity setpoints in"
                           r" MAV_FRAME_GLOBAL_RELATIVE_ALT \(3\).*makes it stop"):
            link.send_velocity((1.0, 0.0, 0.0), frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
        for frame in ardupilot.SETPOINT_FRAMES:
            link.send_velocity((1.0, 0.0, 0.0), frame=frame)
        assert link.stats.sent == 0 or link.stats.sent >= len(ardupilot.SETPOINT_FRAMES)


# --- against the plant's ArduPilot personality ------------------------------------------------


@pytest.fixture
def ardupilot_plant(tmp_path):
    from support import Procs

    group = Procs(tmp_path)
    agent_base, plant_base = free_port_base(2), free_port_base(2)
    proc = group.start(
        "plant",
        [PY, "-m", "sitl_plant", "--vehicles", "2", "--fleet", "ardupilot", "--autopilot", "px4,ardupilot",
         "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base),
         "--gcs-port", "0", "--no-zenoh", "--status-interval-s", "0"],
    )
    wait_for(lambda: "PLANT_READY" in group.log("plant") or proc.poll() is not None, 30, "the plant")
    assert proc.poll() is None, group.log("plant")
    try:
        yield agent_base, plant_base, group
    finally:
        group.close()


@pytest.mark.slow
def test_guided_takeoff_body_velocity_then_a_bad_frame_stops_it_then_brake_and_land(ardupilot_plant):
    agent_base, plant_base, _group = ardupilot_plant
    link = VehicleLink(default_connection(2, agent_base), out=default_out(2, plant_base), system_id=2)
    with link:
        link.wait_heartbeat(timeout_s=10)
        assert link.autopilot is ardupilot.ARDUCOPTER and link.mode_name == "STABILIZE"
        start = link.wait_state()
        link.set_mode_offboard()  # GUIDED
        wait_for(lambda: link.mode_name == "GUIDED", 5, "GUIDED in the heartbeat")
        link.arm()
        link.takeoff(3.0)
        wait_for(lambda: abs(link.state().relative_alt_m - 3.0) < 0.01, 10, "at 3 m")
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            link.send_velocity_body((2.0, 0.5, 0.0))  # forward, right
            time.sleep(0.02)
        moved = link.state()
        yaw = start.yaw_rad
        want_ne = [2.0 * math.cos(yaw) - 0.5 * math.sin(yaw), 2.0 * math.sin(yaw) + 0.5 * math.cos(yaw)]
        np.testing.assert_allclose(moved.velocity_ned_m_s[:2], want_ne, atol=1e-4)
        assert moved.yaw_rad == pytest.approx(yaw)  # yaw rate 0: the heading is kept
        # Another client (not the bridge, which refuses) sends MAV_FRAME_GLOBAL: ArduCopter stops.
        mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=190)
        bad = mav.set_position_target_local_ned_encode(
            0, 2, 1, mavlink.MAV_FRAME_GLOBAL, 1479, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 0
        ).pack(mav)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.sendto(bad, ("127.0.0.1", plant_base + 1))
            wait_for(lambda: np.allclose(link.state().velocity_ned_m_s, 0.0), 2, "stopped by the bad frame")
            assert link.mode_name == "GUIDED"
        finally:
            sock.close()
        with pytest.raises(VehicleError, match="MAV_FRAME_GLOBAL"):
            link.send_velocity((2.0, 0.0, 0.0), frame=mavlink.MAV_FRAME_GLOBAL)
        link.hold()
        wait_for(lambda: link.mode_name == "BRAKE", 5, "BRAKE")
        link.land()
        wait_for(lambda: link.mode_name == "LAND", 5, "LAND")
        wait_for(lambda: not link.armed, 15, "landed and disarmed")
