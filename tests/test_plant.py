"""Acceptance tests of the SITL plant: a real plant process driven over real UDP with pymavlink.

Each test has its own fleet name and its own free port range, and stops its plant on teardown.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import time
from contextlib import ExitStack

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sitl_plant.fleet import Mode, custom_mode_of  # noqa: E402
from sitl_plant.testing import MavClient, PlantProcess, free_udp_base  # noqa: E402
from swarm.geo import Geodetic, geodetic_to_ned  # noqa: E402
from swarm.mavlink import codec  # noqa: E402
from swarm.net import keys  # noqa: E402

pytestmark = pytest.mark.slow
mavlink = mavutil.mavlink
ORIGIN = Geodetic(47.397742, 8.545594, 488.0)
HOLD = custom_mode_of(Mode.HOLD)
OFFBOARD = custom_mode_of(Mode.OFFBOARD)


@pytest.fixture
def stack():
    with ExitStack() as s:
        yield s


def start_plant(stack: ExitStack, tmp_path, fleet: str, n: int = 1, extra=(), zenoh: bool = False) -> PlantProcess:
    base = free_udp_base(2 * n + 2)
    args = [
        "--vehicles", str(n), "--fleet", fleet,
        "--agent-port-base", str(base), "--plant-port-base", str(base + n),
        "--gcs-port", "0", "--status-interval-s", "0", *extra,
    ]
    if not zenoh:
        args.append("--no-zenoh")
    plant = PlantProcess(args, tmp_path / f"plant_{base}.log")
    stack.callback(plant.stop)
    plant.start()
    plant.agent_base = base  # type: ignore[attr-defined]
    plant.plant_base = base + n  # type: ignore[attr-defined]
    return plant


def client(stack: ExitStack, plant: PlantProcess, vehicle: int, key: bytes | None = None) -> MavClient:
    c = MavClient(plant.agent_base + vehicle - 1, vehicle, key=key)  # type: ignore[attr-defined]
    stack.callback(c.close)
    c.wait("HEARTBEAT", timeout_s=10)
    return c


def arm_and_offboard(c: MavClient) -> None:
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    c.stream(0.3, vx=0.0, vy=0.0, vz=0.0)
    assert c.set_mode(6) == mavlink.MAV_RESULT_ACCEPTED
    # The plant sends a heartbeat at once on a mode change (read with the ack, hence fresh=False).
    assert c.wait("HEARTBEAT", lambda m: m.custom_mode == OFFBOARD, fresh=False).base_mode & 128


def test_body_velocity_follows_heading_and_setpoint_loss_holds(stack, tmp_path, fleet):
    plant = start_plant(stack, tmp_path, fleet, n=2)
    yaw = plant.ready["headings_rad"][1]
    assert abs(yaw) > 0.3  # the grid's random headings (seed 0): a real rotation
    c = client(stack, plant, 2)
    att = c.wait("ATTITUDE")
    assert abs(att.yaw - yaw) < 1e-6
    p0 = c.wait("LOCAL_POSITION_NED")
    # Vehicle 2's home is its own start: local (0, 0, 0) although it stands 5 m east in the world.
    assert (p0.x, p0.y, p0.z) == (0.0, 0.0, 0.0)
    assert plant.ready["home_ned_m"][1] == pytest.approx([0.0, 5.0, 0.0], abs=0.01)
    # The mode switch needs a setpoint stream first.
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c.set_mode(6) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    arm_and_offboard(c)

    body = (1.0, 0.5, 0.0)
    last_ns = c.stream(1.0, vx=body[0], vy=body[1], vz=body[2])
    moving = c.wait("LOCAL_POSITION_NED", lambda m: m.vx != 0.0)
    expected = np.array(
        [math.cos(yaw) * body[0] - math.sin(yaw) * body[1], math.sin(yaw) * body[0] + math.cos(yaw) * body[1]]
    )
    assert np.allclose([moving.vx, moving.vy, moving.vz], [*expected, 0.0], atol=1e-6)
    # The displacement runs along the rotated direction.
    disp = np.array([moving.x - p0.x, moving.y - p0.y])
    assert np.linalg.norm(disp) > 0.5
    angle = math.degrees(math.acos(np.dot(disp, expected) / (np.linalg.norm(disp) * np.linalg.norm(expected))))
    assert angle < 0.5
    # GLOBAL_POSITION_INT puts the same point on the geodetic map around the world origin.
    g = c.wait("GLOBAL_POSITION_INT")
    loc = c.latest["LOCAL_POSITION_NED"]
    world = geodetic_to_ned(ORIGIN, g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
    home = plant.ready["home_ned_m"][1]
    assert np.allclose(world[:2], [loc.x + home[0], loc.y + home[1]], atol=0.02)

    # Setpoint loss: HOLD (zero velocity, AUTO LOITER) within 0.6 s of the last setpoint.
    c.recording = True
    stopped = c.wait("LOCAL_POSITION_NED", lambda m: m.vx == 0.0 and m.vy == 0.0, timeout_s=3)
    plant_ns = plant.ready["boot_ns"] + stopped.time_boot_ms * 1_000_000
    delay_s = (plant_ns - last_ns) / 1e9
    assert 0.45 <= delay_s <= 0.6, delay_s
    assert c.wait("HEARTBEAT", lambda m: m.custom_mode == HOLD).custom_mode == HOLD
    status = plant.status()
    assert status["autopilot"]["offboard_loss"] == 1
    assert status["modes"] == {"HOLD": 2}


def test_bad_frames_masks_and_targets_are_refused_and_counted(stack, tmp_path, fleet):
    # A long COM_OF_LOSS_T: this test pauses the setpoint stream while it inspects the plant.
    plant = start_plant(stack, tmp_path, fleet, n=1, extra=["--offboard-loss-s", "30"])
    c = client(stack, plant, 1)
    arm_and_offboard(c)
    c.stream(0.2, vx=0.0, vy=0.0, vz=0.0)
    for _ in range(10):
        c.setpoint(5.0, 0.0, 0.0, frame=mavlink.MAV_FRAME_GLOBAL)
        c.setpoint(5.0, 0.0, 0.0, mask=0b110111111000)  # a position setpoint
        c.setpoint(5.0, 0.0, 0.0, mask=3135)  # an acceleration setpoint
        c.setpoint(5.0, 0.0, 0.0, target_system=9)
    c.stream(0.3, vx=0.0, vy=0.0, vz=0.0)
    assert c.wait("LOCAL_POSITION_NED").vx == 0.0
    status = plant.wait_status(lambda s: s["setpoints_refused"] >= 30)
    assert status["setpoints_refused"] == 30
    assert status["setpoint_refusals"] == {"frame": 10, "type_mask": 20}
    assert status["counters"]["wrong_target"] == 10
    assert c.command(31000) == mavlink.MAV_RESULT_UNSUPPORTED
    assert c.set_mode(4, 4) == mavlink.MAV_RESULT_UNSUPPORTED  # AUTO MISSION is not simulated
    assert c.wait("HEARTBEAT").custom_mode == OFFBOARD  # none of it changed the mode


def test_signing_rejects_unsigned_bad_and_replayed_packets(stack, tmp_path, fleet):
    key_dir = tmp_path / "keys"
    key_dir.mkdir()
    key = os.urandom(32)
    (key_dir / "vehicle_1.key").write_bytes(key)
    plant = start_plant(stack, tmp_path, fleet, n=1, extra=["--mavlink-key", str(key_dir)])
    assert plant.ready["signing"] is True
    # The signed client accepts only signed packets: its heartbeat proves the plant signs.
    c = client(stack, plant, 1, key=key)
    arm_and_offboard(c)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stack.callback(raw.close)
    dest = ("127.0.0.1", plant.plant_base)  # type: ignore[attr-defined]
    unsigned = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    for _ in range(25):  # 0.5 s of unsigned setpoints: ignored, so the offboard stream is lost
        raw.sendto(unsigned.set_position_target_local_ned_encode(0, 1, 1, 8, 3527, 0, 0, 0, 3.0, 0, 0, 0, 0, 0, 0, 0).pack(unsigned), dest)
        c.pump(0.02)
    c.wait("HEARTBEAT", lambda m: m.custom_mode == HOLD, timeout_s=3)
    assert all(m.vx != 3.0 for m in [c.latest["LOCAL_POSITION_NED"]])
    wrong = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
    wrong.signing.secret_key = bytes(32)
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = codec.signing_timestamp(time.time_ns())
    raw.sendto(wrong.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(wrong), dest)
    replayer = mavlink.MAVLink(None, srcSystem=253, srcComponent=190)
    replayer.signing.secret_key = key
    replayer.signing.sign_outgoing = True
    replayer.signing.timestamp = codec.signing_timestamp(time.time_ns())
    packet = replayer.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1).pack(replayer)
    raw.sendto(packet, dest)
    raw.sendto(packet, dest)
    status = plant.wait_status(lambda s: s["signature_failures"] >= 27)
    assert status["rx_errors"]["unsigned"] == 25
    assert status["rx_errors"]["bad_signature"] == 1
    assert status["rx_errors"]["replay"] == 1
    assert status["signature_failures"] == 27
    assert status["armed"] == 1  # the wrongly signed disarm was not obeyed
    assert c.wait("HEARTBEAT").base_mode & 128


def test_malformed_truncated_and_flooded_datagrams_do_not_stop_it(stack, tmp_path, fleet):
    plant = start_plant(stack, tmp_path, fleet, n=2)
    c2 = client(stack, plant, 2)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stack.callback(raw.close)
    dest1 = ("127.0.0.1", plant.plant_base)  # type: ignore[attr-defined]
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    good = mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    corrupt = bytearray(good)
    corrupt[12] ^= 0x55
    rng = np.random.default_rng(3)
    junk = [b"", b"\xfd", b"\xfd\xff\x00", good[:-4], bytes(corrupt), b"\xfe" * 300, os.urandom(65000)]
    junk += [rng.bytes(int(k)) for k in rng.integers(1, 600, 200)]
    junk += [b"\xfd" + rng.bytes(int(k)) for k in rng.integers(1, 300, 200)]
    for data in junk:
        raw.sendto(data, dest1)
    flood = good[:20]
    t_end = time.monotonic() + 1.0
    sent = 0
    while time.monotonic() < t_end:  # as fast as one Python thread can send
        for _ in range(200):
            try:
                raw.sendto(flood, dest1)
                sent += 1
            except BlockingIOError:
                pass
        c2.pump()
    assert sent > 5000
    # Both vehicles still work: the flooded one answers a command, the other streams.
    c2.wait("LOCAL_POSITION_NED", timeout_s=3)
    c1 = client(stack, plant, 1)
    assert c1.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c2.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    status = plant.wait_status(lambda s: s["armed"] == 2)
    assert status["bad_datagrams"] >= 400
    assert status["armed"] == 2
    assert plant.proc.poll() is None
    assert sum(status["rx_errors"].values()) >= 400


def test_takeoff_land_parameters_and_requests(stack, tmp_path, fleet):
    plant = start_plant(stack, tmp_path, fleet, n=1)
    c = client(stack, plant, 1)
    c.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    v = c.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert v.param_value == 1.0
    c.conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 0.5
    c.recording = True
    c.conn.mav.param_request_list_send(1, 1)
    c.wait("PARAM_VALUE")
    c.pump(0.2)
    values = [m for _ns, m in c.received if m.get_type() == "PARAM_VALUE"]
    c.recording = False
    seen = {m.param_id for m in values}
    count = values[0].param_count
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "MPC_XY_VEL_MAX"} <= seen and len(seen) == count
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink.MAV_RESULT_ACCEPTED
    assert c.wait("AUTOPILOT_VERSION", fresh=False).capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == mavlink.MAV_RESULT_ACCEPTED
    home = c.wait("HOME_POSITION", fresh=False)
    assert (home.latitude, home.longitude, home.altitude) == (473977420, 85455940, 488000)
    assert c.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 10000) == mavlink.MAV_RESULT_ACCEPTED
    ext = c.wait("EXTENDED_SYS_STATE", fresh=False)
    assert ext.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    status = c.wait("SYS_STATUS", fresh=False)
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS
    assert c.wait("GPS_RAW_INT", fresh=False).fix_type == 3

    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 1  # disarmed
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    c.wait("HEARTBEAT", lambda m: m.custom_mode == custom_mode_of(Mode.TAKEOFF), fresh=False)
    c.wait("HEARTBEAT", lambda m: m.custom_mode == HOLD, timeout_s=5, fresh=False)
    assert abs(c.wait("LOCAL_POSITION_NED").z + 1.0) < 1e-6
    assert c.wait("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mavlink.MAV_RESULT_DENIED  # in the air
    assert c.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
    c.wait("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=8)  # landed, auto-disarmed
    assert c.wait("LOCAL_POSITION_NED").z == 0.0


def test_truth_on_zenoh_start_command_gcs_port_and_clean_exit(stack, tmp_path, fleet):
    from swarm.messages import FleetCommand, TruthFrame, decode
    from swarm.net import transport

    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stack.callback(gcs.close)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(5)
    plant = start_plant(stack, tmp_path, fleet, n=3, zenoh=True, extra=["--gcs-port", str(gcs.getsockname()[1])])
    session = transport.open_session(transport.ZenohOptions())
    stack.callback(session.close)
    frames: list[TruthFrame] = []
    sub = session.declare_subscriber(keys.plant_truth(fleet), lambda s: frames.append(decode(s.payload.to_bytes(), TruthFrame)))
    stack.callback(sub.undeclare)
    watcher = transport.LivelinessWatcher(session, fleet, "plant")
    stack.callback(watcher.close)

    def wait_for(cond, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}")

    wait_for(lambda: watcher.alive() == {"0"}, 15, "the plant's liveliness token")
    wait_for(lambda: len(frames) >= 5, 15, "truth frames")
    first = frames[-1]
    assert first.t is None and [v.id for v in first.vehicles] == [1, 2, 3]
    assert [v.position for v in first.vehicles] == plant.ready["home_ned_m"]
    assert [v.yaw for v in first.vehicles] == pytest.approx(plant.ready["headings_rad"], abs=1e-12)
    t0 = time.time_ns() + 2_000_000_000
    pub = transport.ReliablePublisher(session, keys.fleet_cmd(fleet))
    stack.callback(pub.close)
    pub.put(FleetCommand(cmd_id="s1", kind="start", issued_ns=time.time_ns(), t0_ns=t0))
    wait_for(lambda: frames[-1].t is not None, 10, "a truth frame with t")
    last = frames[-1]
    assert last.t == pytest.approx((last.stamp_ns - t0) / 1e9, abs=1e-9)
    # The ground port hears the whole swarm.
    sysids = set()
    deadline = time.monotonic() + 5
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    while time.monotonic() < deadline and sysids != {1, 2, 3}:
        data = gcs.recv(65535)
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "HEARTBEAT":
                sysids.add(m.get_srcSystem())
    assert sysids == {1, 2, 3}
    assert plant.stop() == 0
    assert "PLANT_STATUS" in plant.log().splitlines()[-1]
    wait_for(lambda: watcher.alive() == set(), 10, "the plant's token to go")


def test_scenario_initial_table_sets_homes_and_headings(stack, tmp_path, fleet):
    scenario_mod = pytest.importorskip("swarm.formation.scenario")
    path = tmp_path / "square.toml"
    path.write_text(
        'name = "plant-square"\nduration_s = 5.0\n'
        "[formation]\npositions = [[0, 0], [15, 0], [15, 15], [0, 15]]\n"
        "edges = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]\ngain = 5.0\n"
        "[initial]\nperturbation_m = 3.0\nseed = 4\nheadings_deg = [0, 90, 180, -90]\n"
    )
    scn = scenario_mod.load_scenario(str(path))
    expected_pos = scenario_mod.ground_positions_ned_m(scn)  # the formation core's contract
    plant = start_plant(stack, tmp_path, fleet, n=4, extra=["--scenario", str(path)])
    assert np.allclose(plant.ready["home_ned_m"], expected_pos, atol=0.01)
    assert all(p[2] == 0.0 for p in plant.ready["home_ned_m"])  # they start landed
    for got, want_deg in zip(plant.ready["headings_rad"], (0, 90, 180, -90), strict=True):
        assert abs(math.remainder(got - math.radians(want_deg), 2 * math.pi)) < 1e-9


def test_a_stalled_plant_applies_queued_setpoints_at_their_arrival(stack, tmp_path, fleet):
    """The plant stands for physics, which does not stop when the machine stops running the
    plant process: SIGSTOP it for 1 s (longer than the 0.5 s setpoint-loss timeout) while the
    client keeps streaming and changes its setpoint in the middle. After SIGCONT the setpoints
    that queued in the socket are applied at their kernel arrival times: no false failsafe, and
    the vehicle moved as far as the setpoints said, from the moment they arrived."""
    plant = start_plant(stack, tmp_path, fleet, n=1)
    c = client(stack, plant, 1)
    arm_and_offboard(c)
    c.stream(0.3, vx=0.0, vy=0.0, vz=0.0)
    p0 = c.wait("LOCAL_POSITION_NED")
    assert plant.proc is not None
    plant.proc.signal(signal.SIGSTOP)
    try:
        c.stream(0.4, vx=0.0, vy=0.0, vz=0.0)
        switch_ns = c.setpoint(1.0, 0.0, 0.0)
        c.stream(0.6, vx=1.0, vy=0.0, vz=0.0)
    finally:
        plant.proc.signal(signal.SIGCONT)
    c.stream(0.2, vx=1.0, vy=0.0, vz=0.0)
    end_ns = c.setpoint(0.0, 0.0, 0.0)
    c.stream(0.3, vx=0.0, vy=0.0, vz=0.0)
    p1 = c.wait("LOCAL_POSITION_NED")
    moved = math.hypot(p1.x - p0.x, p1.y - p0.y)
    expected = (end_ns - switch_ns) / 1e9  # 1 m/s from the first 1 m/s setpoint to the first zero
    print(f"moved {moved:.3f} m, expected {expected:.3f} m (a plant applying the queue after the gap: 0 m, failsafe)")
    assert moved == pytest.approx(expected, abs=0.03)
    status = plant.status()
    assert status["autopilot"].get("offboard_loss", 0) == 0
    assert status["modes"] == {"OFFBOARD": 1}
    # Applied late, at their arrival: by the drain of every socket after a late wake-up, or (one
    # vehicle, woken inside select) by the socket read itself.
    assert status["counters"].get("late_datagrams", 0) >= 1
