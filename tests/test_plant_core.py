"""The plant's pure parts: MAVLink framing/signing against pymavlink, and the vehicle model
driven with a ManualClock (no processes, no sockets)."""

from __future__ import annotations

import math
import os
import time

import msgspec
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sitl_plant.fleet import (  # noqa: E402
    SETPOINT_MASKS,
    CommandIn,
    Fleet,
    FleetParams,
    Mode,
    custom_mode_of,
)
from sitl_plant.plant import Plant, PlantOptions, grid_positions  # noqa: E402
from swarm.clock import NS_PER_S, ManualClock  # noqa: E402
from swarm.errors import VehicleError  # noqa: E402
from swarm.geo import geodetic_to_ned  # noqa: E402
from swarm.mavlink import codec, signing  # noqa: E402
from swarm.messages import TruthFrame, decode  # noqa: E402

KEY = bytes(range(32))


def _pymav(key: bytes | None = None, sysid: int = 255) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=190)
    mav.robust_parsing = True
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = codec.signing_timestamp(time.time_ns())
    return mav


def _setpoint_bytes(mav, target=1, frame=8, mask=3527, v=(1.0, 0.0, 0.0), yaw=0.0, yaw_rate=0.0) -> bytes:
    msg = mav.set_position_target_local_ned_encode(0, target, 1, frame, mask, 0, 0, 0, *v, 0, 0, 0, yaw, yaw_rate)
    return msg.pack(mav)


# --- framing ---------------------------------------------------------------------------------


def test_our_frames_decode_in_pymavlink_including_signed_and_bundled():
    p = codec.Packer(7, 1)
    now = time.time_ns()
    data = p.message("HEARTBEAT", now, type=2, autopilot=12, base_mode=129, custom_mode=0x60000, system_status=4, mavlink_version=3)
    data += p.message("LOCAL_POSITION_NED", now, time_boot_ms=9, x=1.25, y=-2.5, z=0.0, vx=0.5, vy=0.0, vz=0.0)
    mav = _pymav()
    msgs = mav.parse_buffer(data)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "LOCAL_POSITION_NED"]
    assert msgs[0].custom_mode == 0x60000 and msgs[0].get_srcSystem() == 7
    assert msgs[1].x == 1.25 and msgs[1].y == -2.5 and msgs[1].vz == 0.0  # truncated payload
    assert [m.get_seq() for m in msgs] == [0, 1]

    signed = codec.Packer(7, 1, codec.Signing(KEY))
    frame = signed.message("ATTITUDE", now, time_boot_ms=1, yaw=0.3)
    rx = _pymav()
    rx.signing.secret_key = KEY
    out = rx.parse_buffer(frame)
    assert out[0].get_type() == "ATTITUDE" and abs(out[0].yaw - 0.3) < 1e-6
    assert rx.signing.goodsig_count == 1 and rx.signing.badsig_count == 0


def test_pymavlink_frames_parse_and_bad_input_is_counted():
    mav = _pymav()
    good = _setpoint_bytes(mav)
    errors: dict[str, int] = {}
    frames = codec.parse_datagram(good + good, None, 0, errors)
    assert len(frames) == 2 and not errors
    f = codec.spec(frames[0].msgid).unpack(frames[0].payload)
    assert f["type_mask"] == 3527 and f["vx"] == 1.0 and f["coordinate_frame"] == 8

    corrupt = bytearray(good)
    corrupt[15] ^= 0xFF
    cases = {
        "bad_crc": bytes(corrupt),
        "truncated": good[: len(good) - 3],
        "garbage": b"hello world",
    }
    for why, data in cases.items():
        errors = {}
        assert codec.parse_datagram(data, None, 0, errors) == []
        assert errors.get(why) == 1, (why, errors)
    # Garbage before a good frame: the parser resynchronises and keeps the frame.
    errors = {}
    assert len(codec.parse_datagram(b"\x00\x01junk" + good, None, 0, errors)) == 1
    assert errors == {"garbage": 1}
    # A MAVLink 1 frame is accepted without signing.
    mav1 = mavlink.MAVLink(None, srcSystem=200, srcComponent=1)
    v1 = mav1.heartbeat_encode(6, 8, 0, 0, 0).pack(mav1, force_mavlink1=True)
    assert codec.parse_datagram(v1, None, 0, {})[0].version == 1


def test_signing_rejects_unsigned_wrong_key_replay_and_old_streams():
    now = time.time_ns()
    unsigned = _setpoint_bytes(_pymav())
    signed_mav = _pymav(KEY)
    first = _setpoint_bytes(signed_mav)
    second = _setpoint_bytes(signed_mav)
    wrong = _setpoint_bytes(_pymav(bytes(32)))
    s = codec.Signing(KEY)
    errors: dict[str, int] = {}
    assert codec.parse_datagram(unsigned, s, now, errors) == []
    assert len(codec.parse_datagram(first, s, now, errors)) == 1
    assert codec.parse_datagram(first, s, now, errors) == []  # replayed
    assert len(codec.parse_datagram(second, s, now, errors)) == 1
    assert codec.parse_datagram(wrong, s, now, errors) == []
    assert errors == {"unsigned": 1, "replay": 1, "bad_signature": 1}
    # A new stream more than a minute behind the local signing clock is a replay too.
    old = _pymav(KEY, sysid=42)
    old.signing.timestamp = codec.signing_timestamp(now - 120 * NS_PER_S)
    errors = {}
    assert codec.parse_datagram(_setpoint_bytes(old), s, now, errors) == []
    assert errors == {"replay": 1}


def test_load_keys_file_hex_directory_and_template(tmp_path):
    raw = tmp_path / "all.key"
    raw.write_bytes(KEY)
    assert signing.load_keys(str(raw), [1, 2]) == {1: KEY, 2: KEY}
    d = tmp_path / "keys"
    d.mkdir()
    for i in (1, 2):
        (d / f"vehicle_{i}.key").write_text(bytes([i] * 32).hex() + "\n")
    assert signing.load_keys(str(d), [1, 2]) == {1: bytes([1] * 32), 2: bytes([2] * 32)}
    assert signing.load_keys(str(d / "vehicle_{id}.key"), [2]) == {2: bytes([2] * 32)}
    (tmp_path / "short.key").write_bytes(b"123")
    with pytest.raises(VehicleError, match="short.key"):
        signing.load_keys(str(tmp_path / "short.key"), [1])
    with pytest.raises(VehicleError, match="vehicle_3.key"):
        signing.load_keys(str(d), [3])


# --- the vehicle model -------------------------------------------------------------------------


def _fleet(n=2, headings=None, **params) -> tuple[Fleet, ManualClock]:
    clock = ManualClock(1_000 * NS_PER_S)
    heads = np.zeros(n) if headings is None else np.asarray(headings, dtype=float)
    return Fleet(grid_positions(n, 5.0), heads, FleetParams(**params), clock.now_ns()), clock


def _cmd(command, *params, target=1) -> CommandIn:
    p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
    return CommandIn(command=command, params=p, target_system=target, target_component=1, source_system=255, source_component=190)


def _sp(i, vx, vy, vz, frame=8, mask=3527, yaw=0.0, yaw_rate=0.0, target=None) -> dict:
    return {
        "target_system": i + 1 if target is None else target,
        "target_component": 1,
        "coordinate_frame": frame,
        "type_mask": mask,
        "vx": vx,
        "vy": vy,
        "vz": vz,
        "yaw": yaw,
        "yaw_rate": yaw_rate,
    }


def _run(fleet: Fleet, clock: ManualClock, seconds: float, dt=0.004, feed=None) -> None:
    for _ in range(int(round(seconds / dt))):
        clock.advance_ns(int(dt * NS_PER_S))
        if feed is not None:
            feed(clock.now_ns())
        fleet.step(dt)
        fleet.supervise(clock.now_ns())


def _arm_offboard(fleet: Fleet, clock: ManualClock, i: int = 0) -> None:
    assert fleet.handle_command(i, _cmd(400, 1, target=i + 1), clock.now_ns())[0] == 0
    assert fleet.handle_setpoint(i, _sp(i, 0, 0, 0), clock.now_ns()) == ""
    assert fleet.handle_command(i, _cmd(176, 1, 6, 0, target=i + 1), clock.now_ns())[0] == 0
    assert fleet.mode[i] == Mode.OFFBOARD


def test_body_velocity_rotates_by_heading_and_integrates_exactly():
    yaw = math.radians(30.0)
    fleet, clock = _fleet(2, headings=[yaw, 0.0])
    _arm_offboard(fleet, clock)
    start = fleet.pos[0].copy()
    _run(fleet, clock, 1.0, feed=lambda now: fleet.handle_setpoint(0, _sp(0, 2.0, 1.0, -0.5), now))
    expected = np.array([2 * math.cos(yaw) - math.sin(yaw), 2 * math.sin(yaw) + math.cos(yaw), -0.5])
    assert np.allclose(fleet.vel[0], expected, atol=1e-12)
    assert np.allclose(fleet.pos[0] - start, expected * 1.0, atol=1e-9)
    assert np.array_equal(fleet.pos[1], fleet.home_ned[1])  # the other one never moved
    assert np.allclose(fleet.home_ned, grid_positions(2, 5.0), atol=0.01)  # snapped homes


def test_local_frame_velocity_is_not_rotated_and_masks_are_checked():
    fleet, clock = _fleet(1, headings=[1.0])
    now = clock.now_ns()
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, frame=1), now) == ""
    assert np.allclose(fleet.sp_vel[0], [1, 0, 0])
    for mask in (3527, 1479, 2503, 455):
        assert mask in SETPOINT_MASKS
        assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, mask=mask), now) == ""
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, frame=0), now) == "frame"
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, frame=9), now) == "frame"
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, mask=0b110111111000), now) == "type_mask"  # position
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, mask=3135), now) == "type_mask"  # acceleration
    assert fleet.handle_setpoint(0, _sp(0, math.nan, 0, 0), now) == "nonfinite"
    assert fleet.handle_setpoint(0, _sp(0, 1, 0, 0, target=2), now) == "wrong_target"


def test_offboard_needs_a_stream_and_setpoint_loss_holds():
    fleet, clock = _fleet(1)
    fleet.handle_command(0, _cmd(400, 1), clock.now_ns())
    result, _ = fleet.handle_command(0, _cmd(176, 1, 6, 0), clock.now_ns())
    assert result == 1 and fleet.mode[0] == Mode.HOLD  # TEMPORARILY_REJECTED: no setpoints yet
    fleet.handle_setpoint(0, _sp(0, 1, 0, 0), clock.now_ns())
    clock.advance_ns(int(0.6 * NS_PER_S))  # stale again
    assert fleet.handle_command(0, _cmd(176, 1, 6, 0), clock.now_ns())[0] == 1
    fleet.handle_setpoint(0, _sp(0, 1, 0, 0), clock.now_ns())
    assert fleet.handle_command(0, _cmd(176, 1, 6, 0), clock.now_ns())[0] == 0
    last = clock.now_ns()
    _run(fleet, clock, 0.496)
    assert fleet.mode[0] == Mode.OFFBOARD and fleet.vel[0, 0] == 1.0
    _run(fleet, clock, 0.012)
    assert fleet.mode[0] == Mode.HOLD and np.all(fleet.vel[0] == 0)
    assert 0.5 * NS_PER_S < clock.now_ns() - last <= 0.512 * NS_PER_S
    assert fleet.counters["offboard_loss"] == 1
    assert custom_mode_of(Mode.HOLD) == (4 << 16) | (3 << 24)
    assert custom_mode_of(Mode.OFFBOARD) == 0x60000


def test_first_order_response_and_speed_limit():
    fleet, clock = _fleet(1, tau_s=0.5, max_speed_m_s=3.0)
    _arm_offboard(fleet, clock)
    _run(fleet, clock, 0.5, feed=lambda now: fleet.handle_setpoint(0, _sp(0, 10.0, 0, 0), now))
    # Limited to 3 m/s, then 1 - e^-1 of it after one time constant.
    assert abs(fleet.vel[0, 0] - 3.0 * (1 - math.exp(-1))) < 1e-9
    expected_x = 3.0 * (0.5 - 0.5 * (1 - math.exp(-1)))
    assert abs(fleet.pos[0, 0] - expected_x) < 1e-9


def test_yaw_setpoints_slew_and_yaw_rate_applies():
    fleet, clock = _fleet(1, headings=[0.0])
    _arm_offboard(fleet, clock)
    _run(fleet, clock, 1.0, feed=lambda now: fleet.handle_setpoint(0, _sp(0, 0, 0, 0, mask=2503, yaw=math.pi / 2), now))
    assert abs(fleet.yaw[0] - math.radians(45.0)) < 1e-9  # MPC_YAWRAUTO_MAX = 45 deg/s
    _run(fleet, clock, 0.5, feed=lambda now: fleet.handle_setpoint(0, _sp(0, 0, 0, 0, mask=1479, yaw_rate=0.2), now))
    assert abs(fleet.yaw[0] - (math.radians(45.0) + 0.1)) < 1e-9


def test_takeoff_hold_land_disarm_and_refusals():
    fleet, clock = _fleet(1)
    now = clock.now_ns()
    assert fleet.handle_command(0, _cmd(22, 0, 0, 0, 0, 0, 0, math.nan), now)[0] == 1  # disarmed
    assert fleet.param_set(0, "MIS_TAKEOFF_ALT", 4.0)[1]["param_value"] == 4.0
    fleet.handle_command(0, _cmd(400, 1), now)
    assert fleet.handle_command(0, _cmd(22, 0, 0, 0, 0, 0, 0, math.nan), now)[0] == 0
    assert fleet.mode[0] == Mode.TAKEOFF
    _run(fleet, clock, 1.0)
    assert fleet.landed_state()[0] == 3  # MAV_LANDED_STATE_TAKEOFF
    _run(fleet, clock, 2.5)
    assert fleet.mode[0] == Mode.HOLD and abs(fleet.altitude_m()[0] - 4.0) < 1e-9
    assert fleet.landed_state()[0] == 2
    assert fleet.handle_command(0, _cmd(400, 0), clock.now_ns())[0] == 2  # no disarm in the air
    # An AMSL takeoff altitude (PX4's param7) climbs further.
    assert fleet.handle_command(0, _cmd(22, 0, 0, 0, 0, 0, 0, 488.0 + 6.0), clock.now_ns())[0] == 0
    _run(fleet, clock, 2.0)
    assert abs(fleet.altitude_m()[0] - 6.0) < 1e-9 and fleet.mode[0] == Mode.HOLD
    assert fleet.handle_command(0, _cmd(21), clock.now_ns())[0] == 0
    _run(fleet, clock, 6.0 / 0.7 + 0.1)
    assert fleet.altitude_m()[0] == 0.0 and fleet.armed[0]  # touched down, waiting COM_DISARM_LAND
    _run(fleet, clock, 2.1)
    assert not fleet.armed[0]
    assert fleet.handle_command(0, _cmd(176, 1, 4, 4), clock.now_ns())[0] == 3  # MISSION unsupported
    assert fleet.handle_command(0, _cmd(31000), clock.now_ns())[0] == 3


def test_homes_are_exact_on_the_home_position_grid():
    fleet, _clock = _fleet(9)
    for i in range(9):
        home = fleet.home_position(i, 0)[1]
        lat, lon = home["latitude"] * 1e-7, home["longitude"] * 1e-7
        back = geodetic_to_ned(fleet.params.origin, lat, lon, home["altitude"] * 1e-3)
        assert np.max(np.abs(back - fleet.home_ned[i])) < 1e-6


def test_requests_and_parameters():
    fleet, clock = _fleet(3)
    now = clock.now_ns()
    result, reply = fleet.handle_command(2, _cmd(512, 148, target=3), now)
    assert result == 0 and reply.messages[0][0] == "AUTOPILOT_VERSION"
    result, reply = fleet.handle_command(2, _cmd(512, 242, target=3), now)
    home = reply.messages[0][1]
    assert home["latitude"] > 473977420  # vehicle 3 is 5 m north of the origin on the grid
    assert fleet.handle_command(2, _cmd(512, 397, target=3), now)[0] == 3
    result, reply = fleet.handle_command(0, _cmd(520, 1), now)
    assert result == 0 and reply.messages[0][0] == "AUTOPILOT_VERSION"
    assert fleet.handle_command(0, _cmd(511, 32, 20000), now)[0] == 0
    name, value = fleet.param_value(2, "MAV_SYS_ID")
    # Integer parameters travel bytewise in the float, as PX4 sends them.
    assert value["param_type"] == 6
    assert np.frombuffer(np.float32(value["param_value"]).tobytes(), np.int32)[0] == 3
    assert fleet.param_value(0, "NO_SUCH") is None
    assert fleet.param_set(0, "COM_OF_LOSS_T", 1.5)[1]["param_value"] == 1.5
    assert fleet.loss_ns[0] == int(1.5 * NS_PER_S)


def test_truth_frame_matches_the_contract():
    cfg = PlantOptions(vehicles=3, fleet="t", zenoh=None)
    plant = Plant(cfg, clock=ManualClock(5 * NS_PER_S))
    frame = plant.truth_frame(6 * NS_PER_S)
    data = msgspec.json.decode(msgspec.json.encode(frame))
    assert set(data) == {"stamp_ns", "t", "vehicles", "v"} and data["t"] is None
    assert set(data["vehicles"][0]) == {"id", "position", "velocity", "yaw"}
    assert [v["id"] for v in data["vehicles"]] == [1, 2, 3]
    assert decode(msgspec.json.encode(frame), TruthFrame).vehicles[1].position == pytest.approx([0.0, 5.0, 0.0], abs=0.01)
    plant._t0_ns = 5 * NS_PER_S
    assert plant.truth_frame(6 * NS_PER_S).t == 1.0


def test_config_errors_name_the_option():
    with pytest.raises(VehicleError, match="--vehicles"):
        Plant(PlantOptions(vehicles=0))
    with pytest.raises(VehicleError, match="--agent-port-base"):
        Plant(PlantOptions(vehicles=4, agent_port_base=14580, plant_port_base=14582))
    with pytest.raises(VehicleError, match="--telemetry-hz"):
        Plant(PlantOptions(vehicles=1, rate_hz=50, telemetry_hz=100))
