"""The MAVLink bridge against the real SITL plant process (UDP, PX4 ports and conventions)."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
from support import PY, free_port_base, wait_for

from swarm import geo
from swarm.errors import VehicleError
from swarm.mavlink.conventions import default_connection, default_out, parse_out
from swarm.mavlink.link import VehicleLink, mavlink
from swarm.mavlink.px4 import HOLD as PX4_HOLD
from swarm.mavlink.px4 import OFFBOARD as PX4_OFFBOARD
from swarm.mavlink.px4 import mode_name as px4_mode_name
from swarm.mavlink.signing import load_key
from swarm.mavlink.timesync import BootClockMap, OriginEstimate

N_VEHICLES = 5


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
    from support import Procs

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


def frame(name: str, sysid: int = 7, compid: int = 1, **fields) -> bytes:
    """One encoded MAVLink 2 frame (fields default to 0)."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    kinds = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    values = {}
    for f in cls.fieldnames:
        n = lengths[f]
        default = 0 if not n else (b"" if kinds[f] == "char" else [0] * n)
        values[f] = fields.get(f, default)
    return cls(**values).pack(mav)


def heartbeat(sysid: int = 7, armed: bool = False, custom_mode: int = PX4_HOLD) -> bytes:
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return frame("HEARTBEAT", sysid, type=mavlink.MAV_TYPE_QUADROTOR, autopilot=mavlink.MAV_AUTOPILOT_PX4,
                 base_mode=base, custom_mode=custom_mode, system_status=mavlink.MAV_STATE_STANDBY,
                 mavlink_version=3)


def position(boot_ms: int, x: float, sysid: int = 7) -> bytes:
    """ATTITUDE + LOCAL_POSITION_NED in one datagram (as the plant batches them)."""
    return (frame("ATTITUDE", sysid, time_boot_ms=boot_ms, yaw=0.5)
            + frame("LOCAL_POSITION_NED", sysid, time_boot_ms=boot_ms, x=x, z=-5.0))


def hostile_datagrams(sysid: int) -> list[bytes]:
    """What a foreign sender sprays: every one must be dropped and counted, never believed."""
    return [
        heartbeat(sysid=sysid, armed=True),  # a spoofed heartbeat of the vehicle itself
        heartbeat(sysid=sysid + 50, armed=True),  # another system
        position(10**9, 999.0, sysid=sysid),
        b"\xfd\x09garbage-that-is-not-mavlink",
        b"\x00" * 40,
        heartbeat(sysid=sysid)[:7],  # truncated frames
        position(5, 1.0, sysid=sysid)[:30],
        frame("COMMAND_ACK", sysid, command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
              result=mavlink.MAV_RESULT_DENIED, target_system=99, target_component=1),
    ]


class FakeVehicle:
    """A PX4-like vehicle on a real UDP socket: sends what the test says, answers COMMAND_LONG."""

    def __init__(self, link_port: int, sysid: int = 7) -> None:
        self.sysid = sysid
        self.dest = ("127.0.0.1", link_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.commands: list = []
        self.received = 0  # datagrams from the link
        self.answer: list[bytes] = []  # extra datagrams sent before each real ACK
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            self.received += 1
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() != "COMMAND_LONG" or msg.target_system != self.sysid:
                    continue
                self.commands.append(msg)
                for extra in self.answer:
                    self.send(extra)
                self.send(frame("COMMAND_ACK", self.sysid, command=msg.command, result=mavlink.MAV_RESULT_ACCEPTED,
                                target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


def test_foreign_traffic_is_dropped_counted_and_per_datagram_parsing_survives_truncation():
    port = free_port_base(1)
    link = VehicleLink(f"udpin:127.0.0.1:{port}", system_id=7, heartbeat_period_s=0.1)
    with link:
        assert link.rcvbuf_bytes >= 1 << 20
        vehicle, hostile = FakeVehicle(port), FakeVehicle(port, sysid=7)
        try:
            vehicle.send(heartbeat())
            assert link.wait_heartbeat(timeout_s=2) == 7
            assert link.vehicle_address == vehicle.address
            vehicle.send(frame("HOME_POSITION", latitude=473977420, longitude=85455940, altitude=488000))
            vehicle.send(position(1000, 1.0))
            assert link.wait_state(timeout_s=2).position_local_ned_m[0] == pytest.approx(1.0)

            # A foreign address: dropped unparsed, whatever it sends, and it hears nothing from us.
            junk = hostile_datagrams(7)
            for data in junk * 20:
                hostile.send(data)
            vehicle.send(position(1100, 2.0))
            wait_for(lambda: link.stats.foreign_address == len(junk) * 20, 2, "foreign datagrams counted")
            wait_for(lambda: link.state().position_local_ned_m[0] == pytest.approx(2.0), 2, "the real position")
            assert not link.armed and link.stats.bad_data == 0 and link.stats.foreign_system == 0
            time.sleep(0.25)  # >= 2 of our heartbeats
            assert vehicle.received >= 2 and hostile.received == 0

            # From the vehicle's own address: a truncated frame, then a whole one in the next
            # datagram (one shared stream buffer would glue them and lose the heartbeat).
            vehicle.send(heartbeat()[:9])
            vehicle.send(heartbeat(custom_mode=PX4_OFFBOARD))
            wait_for(lambda: link.in_offboard, 2, "the heartbeat after a truncated datagram")
            assert link.stats.bad_data == 1 and "incomplete frame" in link.stats.bad_data_reason
            vehicle.send(b"\xfd\xff" + b"\x55" * 20 + position(1200, 3.0))  # garbage, then frames
            wait_for(lambda: link.state().position_local_ned_m[0] == pytest.approx(3.0), 2, "after garbage")
            assert link.stats.bad_data >= 2

            # Another system id through the vehicle's link: counted, not believed.
            vehicle.send(heartbeat(sysid=8, armed=True) + position(1300, 50.0, sysid=8))
            wait_for(lambda: link.stats.foreign_system == 3, 2, "foreign system counted")
            assert link.stats.by_type["FOREIGN_HEARTBEAT"] == 1
            assert not link.armed and link.state().position_local_ned_m[0] == pytest.approx(3.0)

            # A refusal addressed to another GCS, before the real ACK: ignored, the command works.
            vehicle.answer = [frame("COMMAND_ACK", command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                    result=mavlink.MAV_RESULT_DENIED, target_system=99, target_component=1),
                              frame("COMMAND_ACK", command=mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                    result=mavlink.MAV_RESULT_DENIED, target_system=245, target_component=42)]
            link.arm(timeout_s=1.0, retries=0)
            assert link.stats.foreign_ack == 2
            assert [c.command for c in vehicle.commands].count(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == 1
            assert link.stats.dropped_counts() == {
                "mavlink_bad_data": link.stats.bad_data,
                "mavlink_foreign_address": len(junk) * 20,
                "mavlink_foreign_system": 3,
                "mavlink_foreign_ack": 2,
            }
        finally:
            vehicle.close()
            hostile.close()


def test_a_silent_vehicle_may_come_back_from_a_new_address():
    port = free_port_base(1)
    with VehicleLink(f"udpin:127.0.0.1:{port}", system_id=7, heartbeat_period_s=0) as link:
        link.relock_after_s = 0.3
        first, second = FakeVehicle(port), FakeVehicle(port)
        try:
            first.send(heartbeat())
            link.wait_heartbeat(timeout_s=2)
            second.send(heartbeat(custom_mode=PX4_OFFBOARD))  # the vehicle is alive: not it
            wait_for(lambda: link.stats.foreign_address == 1, 2, "counted")
            time.sleep(0.4)
            second.send(position(10, 1.0) + heartbeat(sysid=8))  # no heartbeat of system 7: not it
            wait_for(lambda: link.stats.foreign_address == 2, 2, "counted")
            assert link.vehicle_address == first.address
            second.send(heartbeat(custom_mode=PX4_OFFBOARD))
            wait_for(lambda: link.vehicle_address == second.address, 2, "the new address")
            assert link.in_offboard
            first.send(heartbeat())
            wait_for(lambda: link.stats.foreign_address == 3, 2, "the old address is foreign now")
        finally:
            first.close()
            second.close()


@pytest.mark.slow
def test_foreign_sender_beside_the_plant_is_dropped_and_the_vehicle_keeps_flowing(plant):
    agent_base, _ = plant
    with link_for(plant, 4) as link:
        link.wait_state(timeout_s=10)
        assert link.vehicle_address is not None and link.vehicle_address[1] == plant[1] + 3
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        junk = hostile_datagrams(4)
        try:
            before = link.state().updates
            deadline = time.monotonic() + 1.0
            sent = 0
            while time.monotonic() < deadline:
                for data in junk:
                    sock.sendto(data, ("127.0.0.1", agent_base + 3))
                    sent += 1
                time.sleep(0.002)
            wait_for(lambda: link.stats.foreign_address == sent, 5, "every foreign datagram counted")
            assert link.state().updates > before + 10  # the vehicle's state kept flowing
            link.arm()  # commands still work (the foreign DENIED was for target 99, from elsewhere)
            wait_for(lambda: link.armed, 5, "armed")
            link.disarm()
            wait_for(lambda: not link.armed, 5, "disarmed")
            assert link.stats.bad_data == 0 and link.stats.foreign_system == 0
            assert link.stats.dropped_counts() == {"mavlink_foreign_address": sent}
            assert link.state().position_local_ned_m[0] != 999.0
        finally:
            sock.close()


@pytest.mark.slow
def test_udpin_without_out_answers_only_the_vehicle(plant):
    # No out=: replies go where the vehicle sends from (PX4: its own port), nowhere else.
    agent_base, _ = plant
    with VehicleLink(default_connection(5, agent_base), system_id=5) as link:
        link.wait_state(timeout_s=10)
        link.arm()
        wait_for(lambda: link.armed, 5, "armed without out=")
        link.disarm()
        assert link._conn.clients == {link.vehicle_address}


def test_monitor_line_shows_each_agents_dropped_total():
    from ground_station.monitor import build_snapshot, summary_line
    from swarm.messages import AgentStatus

    now = 10**18
    statuses = {
        1: (AgentStatus(agent_id=1, stamp_ns=now, state="running",
                        dropped={"mavlink_foreign_address": 40, "AgentState": 2}), now),
        2: (AgentStatus(agent_id=2, stamp_ns=now, state="running"), now),
    }
    snap = build_snapshot(fleet="f", now_ns=now, statuses=statuses, alive={1, 2, 3})
    line = summary_line(snap)
    assert line.startswith("t - | agents: 1 -, 2 running | max |e|")
    assert line.endswith(" | dropped 1:42 2:0 3:-")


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


def test_name_cache_answers_without_a_lookup_on_the_callers_thread():
    """The plant's destinations (swarm.mavlink.udp.NameCache): IP literals at once and no thread,
    names from a background thread, a name that does not resolve is None (nothing is sent to
    it), never a host name handed to sendto (which would look it up per datagram)."""
    from swarm.mavlink.udp import NameCache

    literal = NameCache(["127.0.0.1", "10.89.0.4"])
    try:
        assert literal.lookup("127.0.0.1") == "127.0.0.1" and literal.lookup("10.89.0.4") == "10.89.0.4"
        assert literal._thread is None
    finally:
        literal.close()
    names = NameCache(["localhost", "no-such-agent.invalid"], period_s=0.05)
    try:
        assert names.lookup("localhost") == "127.0.0.1"
        assert names.lookup("no-such-agent.invalid") is None
        assert names.lookup("never-asked") is None
        assert names._thread is not None and names._thread.is_alive()
    finally:
        names.close()
    assert names._thread is None


def test_a_link_without_a_reader_thread_is_read_by_its_caller():
    """reader_thread=False (the real-time agent: its loop reads the link between ticks): the
    blocking calls read while they wait, read_until_ns delivers each state in the caller's
    thread as it arrives, and the link's own heartbeat still goes out."""
    port = free_port_base(1)
    link = VehicleLink(f"udpin:127.0.0.1:{port}", system_id=7, heartbeat_period_s=0.1, reader_thread=False)
    before = threading.active_count()
    with link:
        assert threading.active_count() == before  # no thread of its own
        vehicle = FakeVehicle(port)
        try:
            vehicle.send(heartbeat())
            assert link.wait_heartbeat(timeout_s=2) == 7
            vehicle.send(frame("HOME_POSITION", latitude=473977420, longitude=85455940, altitude=488000))
            vehicle.send(position(1000, 1.0))
            assert link.wait_state(timeout_s=2).position_local_ned_m[0] == pytest.approx(1.0)
            link.arm(timeout_s=1.0, retries=0)  # its ACK is read while command_long waits
            assert [c.command for c in vehicle.commands][-1] == mavlink.MAV_CMD_COMPONENT_ARM_DISARM

            seen: list[tuple[float, str, int]] = []
            link.on_state = lambda vs: seen.append((vs.position_local_ned_m[0], threading.current_thread().name, time.monotonic_ns()))
            vehicle.send(position(1100, 2.0))
            time.sleep(0.05)
            assert seen == []  # nobody reads meanwhile
            start = time.monotonic_ns()
            timer = threading.Timer(0.1, lambda: vehicle.send(position(1200, 3.0)))
            timer.start()
            link.read_until_ns(time.time_ns() + 300_000_000)
            timer.join()
            assert [x for x, _, _ in seen] == [2.0, 3.0]
            assert {name for _, name, _ in seen} == {threading.current_thread().name}
            assert seen[0][2] - start < 20_000_000  # the queued one at once
            assert 80_000_000 < seen[1][2] - start < 200_000_000  # the next one as it arrived
            assert vehicle.received >= 3  # the arm, and our heartbeats while reading
        finally:
            vehicle.close()
