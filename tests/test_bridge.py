"""The MAVLink bridge against the real SITL plant process (UDP, PX4 ports and conventions)."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from conftest import PY, free_port_base, wait_for

from swarm import geo
from swarm.errors import VehicleError
from swarm.mavlink_bridge import (
    PX4_HOLD,
    PX4_OFFBOARD,
    BootClockMap,
    OriginEstimate,
    VehicleLink,
    default_connection,
    default_out,
    load_key,
    parse_out,
    px4_mode_name,
)

N_VEHICLES = 4


def start_plant(procs, name: str, vehicles: int, extra: list[str] = ()) -> tuple[int, int]:
    agent_base = free_port_base(vehicles)
    plant_base = free_port_base(vehicles)
    proc = procs.start(
        name,
        [PY, "-m", "sitl_plant", "--vehicles", str(vehicles), "--fleet", "bridge",
         "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base),
         "--gcs-port", "0", "--no-zenoh", *extra],
    )
    wait_for(lambda: "PLANT_READY" in procs.log(name) or proc.poll() is not None, 30, "the plant")
    assert proc.poll() is None, procs.log(name)
    return agent_base, plant_base


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    from conftest import Procs

    group = Procs(tmp_path_factory.mktemp("bridge"))
    try:
        yield start_plant(group, "plant", N_VEHICLES)
    finally:
        group.close()


def link_for(plant_ports, vehicle: int, **kw) -> VehicleLink:
    agent_base, plant_base = plant_ports
    return VehicleLink(
        default_connection(vehicle, agent_base), out=default_out(vehicle, plant_base), system_id=vehicle, **kw
    )


def test_px4_conventions_and_helpers(tmp_path):
    assert default_connection(3) == "udpin:0.0.0.0:14542"
    assert default_out(3) == ("127.0.0.1", 14582)
    assert PX4_OFFBOARD == 0x60000 and px4_mode_name(PX4_HOLD) == "AUTO.LOITER"
    assert parse_out("10.0.0.2:14581") == ("10.0.0.2", 14581)
    with pytest.raises(VehicleError, match="HOST:PORT"):
        parse_out("nowhere")
    key = tmp_path / "k"
    key.write_bytes(bytes(range(32)))
    assert load_key(key) == bytes(range(32))
    key.write_text(bytes(range(32)).hex())
    assert load_key(key) == bytes(range(32))
    key.write_bytes(b"short")
    with pytest.raises(VehicleError, match="32 bytes"):
        load_key(key)


def test_boot_clock_map_removes_receive_jitter():
    rng = np.random.default_rng(1)
    wall0 = 1_800_000_000_000_000_000
    m = BootClockMap()
    errors, raw = [], []
    for k in range(1000):
        true_ns = wall0 + 1_000_000_000 + k * 20_000_000 + int(rng.uniform(0, 1_000_000))
        boot_ms = (true_ns - wall0) // 1_000_000  # the autopilot truncates to milliseconds
        recv = true_ns + 200_000 + int(rng.exponential(3e6))  # 0.2 ms + a jittery queue
        errors.append(m.stamp_ns(boot_ms, recv) - true_ns)
        raw.append(recv - true_ns)
    tail = np.array(errors[100:])
    # What remains: the smallest one-way latency (0.2 ms, unobservable), the millisecond
    # truncation (+-0.5 ms) and the slow drift allowance; arrival stamps carry the 3 ms queue.
    assert 0 <= tail.mean() < 500_000
    assert np.percentile(np.abs(tail), 99) < 1_000_000
    assert np.median(raw) > 2_000_000
    # A reboot (boot time going backwards) restarts the mapping.
    assert m.stamp_ns(5, wall0 + 10**12) <= wall0 + 10**12


def test_origin_estimate_refines_the_rounded_origin():
    true_origin = geo.Geodetic(47.3977423456, 8.5455947891, 488.1234)
    rounded = geo.Geodetic(round(true_origin.lat_deg, 7), round(true_origin.lon_deg, 7), 488.123)
    est = OriginEstimate()
    est.report(rounded, "home_position")
    assert est.origin() == rounded
    rng = np.random.default_rng(3)
    local = np.zeros(3)
    for _ in range(600):
        local = local + rng.uniform(-0.3, 0.3, 3)
        g = geo.ned_to_geodetic(true_origin, local)
        est.add(int(round(g.lat_deg * 1e7)), int(round(g.lon_deg * 1e7)), int(round(g.alt_m * 1e3)),
                tuple(float(x) for x in local))
    def err_m(origin):
        return float(np.linalg.norm(geo.geodetic_difference_ned(origin, true_origin, true_origin)[:2]))
    assert err_m(rounded) > 0.002
    assert err_m(est.origin()) < 0.0005
    est.report(geo.Geodetic(47.5, 8.5, 400.0), "home_position")  # moved: an estimator reset
    assert est.samples == 0


@pytest.mark.slow
def test_state_is_read_in_the_background_with_precise_geodetic_position(plant):
    with link_for(plant, 1) as link:
        assert link.wait_heartbeat(timeout_s=10) == 1
        state = link.wait_state(timeout_s=10)
        assert state.system_id == 1
        assert state.geodetic_source == "local+origin"
        glo = link._global  # the raw GLOBAL_POSITION_INT the plant sent
        assert abs(state.lat_deg - glo.lat * 1e-7) < 2e-7 and abs(state.lon_deg - glo.lon * 1e-7) < 2e-7
        assert abs(state.alt_m - glo.alt * 1e-3) < 0.01
        home = link.origin
        back = geo.geodetic_to_ned(home, state.lat_deg, state.lon_deg, state.alt_m)
        np.testing.assert_allclose(back, state.position_local_ned_m, atol=1e-6)
        assert state.stamp_ns <= state.received_ns
        first = state.updates
        wait_for(lambda: link.state().updates > first + 10, 5, "more state updates")
        assert link.stats.bad_data == 0
        assert not link.armed and px4_mode_name(link.custom_mode) == "AUTO.LOITER"


@pytest.mark.slow
def test_refusal_names_the_command_and_result(plant):
    with link_for(plant, 2) as link:
        link.wait_heartbeat(timeout_s=10)
        link.arm()
        # PX4 (and the plant) refuse OFFBOARD unless setpoints are already streaming.
        with pytest.raises(VehicleError) as err:
            link.set_mode_offboard(retries=0)
        assert str(err.value) == "vehicle 2 refused MAV_CMD_DO_SET_MODE: MAV_RESULT_TEMPORARILY_REJECTED"
        assert err.value.result == 1 and err.value.command == 176
        link.disarm()
        wait_for(lambda: not link.armed, 5, "disarmed")


@pytest.mark.slow
def test_body_velocity_follows_the_heading_then_hold_and_land(plant):
    with link_for(plant, 3) as link:
        link.wait_heartbeat(timeout_s=10)
        start = link.wait_state()
        link.arm()
        link.start_offboard(stream_s=0.6)
        wait_for(lambda: link.in_offboard, 5, "OFFBOARD in the heartbeat")
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            link.send_velocity_body((2.0, 0.5, -1.0))  # forward, right, up
            time.sleep(0.02)
        moved = link.state()
        yaw = start.yaw_rad
        want_ne = [2.0 * math.cos(yaw) - 0.5 * math.sin(yaw), 2.0 * math.sin(yaw) + 0.5 * math.cos(yaw)]
        np.testing.assert_allclose(moved.velocity_ned_m_s[:2], want_ne, atol=1e-4)
        assert moved.velocity_ned_m_s[2] == pytest.approx(-1.0)
        assert moved.yaw_rad == pytest.approx(yaw)  # yaw rate 0: the heading is kept
        assert moved.relative_alt_m > 0.5
        link.hold()
        wait_for(lambda: link.mode_name == "AUTO.LOITER", 5, "HOLD")
        wait_for(lambda: np.allclose(link.state().velocity_ned_m_s, 0.0), 5, "stopped")
        link.land()
        wait_for(lambda: link.mode_name == "AUTO.LAND", 5, "LAND")


@pytest.mark.slow
def test_malformed_datagrams_are_counted_not_fatal(plant):
    agent_base, _ = plant
    with link_for(plant, 4) as link:
        link.wait_state(timeout_s=10)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            for junk in (b"\xfd\x09garbage-that-is-not-mavlink", b"\xfe\x05\x00\x00\x00\x00" + b"\x00" * 9, b"\x00" * 40):
                sock.sendto(junk, ("127.0.0.1", agent_base + 3))
        finally:
            sock.close()
        wait_for(lambda: link.stats.bad_data > 0, 5, "bad data counted")
        before = link.state().updates
        wait_for(lambda: link.state().updates > before + 5, 5, "states still flowing")


def test_absent_vehicle_and_a_taken_port_are_clear_errors():
    base = free_port_base(1)
    with VehicleLink(default_connection(9, base - 8), out=("127.0.0.1", base), system_id=9) as link:
        with pytest.raises(VehicleError, match=r"no heartbeat from vehicle 9 on udpin:0\.0\.0\.0:\d+ .*within 0\.3 s"):
            link.wait_heartbeat(timeout_s=0.3)
        with pytest.raises(VehicleError, match="no heartbeat yet"):
            link.arm()
        # A second agent of the same vehicle would share the port and steal its packets.
        twin = VehicleLink(default_connection(9, base - 8), system_id=9)
        with pytest.raises(VehicleError, match=f"vehicle 9: UDP port {base} is taken"):
            twin.open()


@pytest.mark.slow
def test_signing(procs, tmp_path):
    key = bytes(range(100, 132))
    key_file = tmp_path / "fleet.key"
    key_file.write_bytes(key)
    ports = start_plant(procs, "signed_plant", 3, ["--mavlink-key", str(key_file)])
    with link_for(ports, 1, key=load_key(key_file)) as link:
        link.wait_heartbeat(timeout_s=10)
        link.arm()
        wait_for(lambda: link.armed, 5, "armed over a signed link")
        assert link.stats.bad_data == 0
    with link_for(ports, 2, key=bytes(32)) as wrong:  # wrong key: every packet fails its signature
        with pytest.raises(VehicleError, match="no heartbeat from vehicle 2"):
            wrong.wait_heartbeat(timeout_s=1.5)
        assert wrong.stats.bad_data > 0
    with link_for(ports, 3) as unsigned:  # we read signed packets, but the vehicle ignores ours
        unsigned.wait_heartbeat(timeout_s=10)
        with pytest.raises(VehicleError, match="vehicle 3 did not acknowledge MAV_CMD_COMPONENT_ARM_DISARM"):
            unsigned.arm(timeout_s=0.3, retries=1)
