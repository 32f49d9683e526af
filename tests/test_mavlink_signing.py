"""MAVLink 2 signing between each agent and its own vehicle, against the real plant process
over UDP: per-vehicle keys from swarm.mavlink.signing.make_keys; setpoints signed with the
wrong key (or another vehicle's key), unsigned, replayed, or with an old timestamp are refused
and counted by reason; telemetry is signed with the vehicle's own key."""

from __future__ import annotations

import os
import socket
import stat
import time

import pytest
from support import free_port_base, wait_for

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink: signing needs MAVLink 2

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from swarm.errors import VehicleError  # noqa: E402
from swarm.mavlink import signing  # noqa: E402

_EPOCH_2015_S = 1_420_070_400
_ONE_MINUTE = 60 * 100_000  # signing time is in 10 us units


def _signing_now() -> int:
    return int((time.time() - _EPOCH_2015_S) * 100_000)


class _Capture:
    """A file for pymavlink that keeps the bytes of the last packet instead of sending them."""

    def __init__(self) -> None:
        self.last = b""

    def write(self, data: bytes) -> None:
        self.last = bytes(data)


class Sender:
    """Builds setpoint packets as a ground station/agent would (pymavlink, optional signing)."""

    def __init__(self, key: bytes | None, *, link_id: int = 1, timestamp: int | None = None,
                 mavlink1: bool = False) -> None:
        self._out = _Capture()
        self.mav = mavlink2.MAVLink(self._out, srcSystem=255, srcComponent=190)
        self.mavlink1 = mavlink1
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = _signing_now() if timestamp is None else timestamp

    def setpoint(self, target: int, vx: float = 1.0) -> bytes:
        msg = self.mav.set_position_target_local_ned_encode(
            0, target, 1, mavlink2.MAV_FRAME_BODY_NED, 3527,
            0.0, 0.0, 0.0, vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        )
        self.mav.send(msg, force_mavlink1=self.mavlink1)
        return self._out.last


def test_make_mavlink_keys_writes_private_distinct_32_byte_keys(tmp_path):
    paths = signing.make_keys(tmp_path / "keys", 4)
    assert paths == [tmp_path / "keys" / f"vehicle_{i}.key" for i in range(1, 5)]
    assert paths == [signing.key_path(tmp_path / "keys", i) for i in range(1, 5)]
    assert stat.S_IMODE((tmp_path / "keys").stat().st_mode) == 0o700
    keys = [signing.load_key(p) for p in paths]
    assert all(len(k) == 32 for k in keys) and len(set(keys)) == 4
    for p in paths:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
        assert p.read_bytes() == signing.load_key(p)
    again = signing.make_keys(tmp_path / "keys", 4)  # a new call: new keys
    assert [signing.load_key(p) for p in again] != keys
    # The plant reads the same files through its own loader (the shared convention).
    by_vehicle = signing.load_keys(str(tmp_path / "keys"), [1, 2, 3, 4])
    assert [by_vehicle[i] for i in range(1, 5)] == [signing.load_key(p) for p in again]


def test_load_mavlink_key_accepts_hex_and_names_a_bad_file(tmp_path):
    key = bytes(range(32))
    (tmp_path / "hex.key").write_text(key.hex().upper() + "\n")
    assert signing.load_key(tmp_path / "hex.key") == key
    (tmp_path / "short.key").write_bytes(b"x" * 31)
    with pytest.raises(VehicleError, match="short.key holds 31 bytes"):
        signing.load_key(tmp_path / "short.key")
    with pytest.raises(VehicleError, match="missing.key"):
        signing.load_key(tmp_path / "missing.key")
    with pytest.raises(VehicleError, match="at least one vehicle"):
        signing.make_keys(tmp_path / "none", 0)


@pytest.fixture
def signed_plant(tmp_path):
    """A 2-vehicle plant with per-vehicle keys; yields (plant, keys, agent port base, plant port base)."""
    from sitl_plant.testing import PlantProcess

    key_paths = signing.make_keys(tmp_path / "keys", 2)
    keys = [signing.load_key(p) for p in key_paths]
    agent_base, plant_base = free_port_base(2), None
    while plant_base is None or abs(plant_base - agent_base) < 2:
        plant_base = free_port_base(2)
    plant = PlantProcess(
        ["--vehicles", "2", "--no-zenoh", "--gcs-port", "0", "--status-interval-s", "0",
         "--mavlink-key", str(tmp_path / "keys"),
         "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base)],
        tmp_path / "plant.log",
    )
    try:
        plant.start()
        assert plant.ready["signing"] is True
        yield plant, keys, agent_base, plant_base
    finally:
        plant.stop()


def _counts(plant) -> dict[str, int]:
    status = plant.status()
    out = dict(status["rx_errors"])
    out["accepted"] = status["counters"].get("setpoints_accepted", 0)
    return out


@pytest.mark.slow
def test_plant_refuses_forged_unsigned_and_replayed_setpoints(signed_plant):
    from sitl_plant.testing import MavClient

    plant, (key1, key2), agent_base, plant_base = signed_plant
    vehicle1 = ("127.0.0.1", plant_base)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        # Telemetry is signed with each vehicle's own key: vehicle 1's verifies with key 1,
        # vehicle 2's does not verify with key 1 (pymavlink reports it as bad data).
        with MavClient(agent_base, 1, key=key1) as good, MavClient(agent_base + 1, 2, key=key1) as bad:
            good.wait("HEARTBEAT", timeout_s=10)
            wait_for(lambda: bad.pump(0.05) or bad.bad_data >= 3, 10, "vehicle 2's frames refused")
            assert "HEARTBEAT" not in bad.latest
            assert good.conn.mav.signing.goodsig_count > 0

        def expect(what: str, **deltas: int) -> None:
            def reached():
                now = _counts(plant)
                return all(now.get(k, 0) - before.get(k, 0) >= v for k, v in deltas.items()) and now
            after = wait_for(reached, 10, what, poll_s=0.05)
            for k in ("accepted", "bad_signature", "unsigned", "replay"):
                assert after.get(k, 0) - before.get(k, 0) == deltas.get(k, 0), (what, k, before, after)

        before = _counts(plant)
        agent1 = Sender(key1, link_id=1)
        captured = [agent1.setpoint(1, vx=0.5) for _ in range(3)]
        for packet in captured:
            sock.sendto(packet, vehicle1)
        expect("the rightful agent's setpoints", accepted=3)

        before = _counts(plant)
        forgers = [Sender(os.urandom(32), link_id=2), Sender(key2, link_id=3)]  # wrong / vehicle 2's key
        for forger in forgers:
            for _ in range(2):
                sock.sendto(forger.setpoint(1, vx=9.0), vehicle1)
        expect("forged setpoints", bad_signature=4)

        before = _counts(plant)
        for unsigned in (Sender(None), Sender(None, mavlink1=True)):
            sock.sendto(unsigned.setpoint(1, vx=9.0), vehicle1)
        expect("unsigned setpoints", unsigned=2)

        before = _counts(plant)
        for packet in captured:  # captured on the wire, re-sent later
            sock.sendto(packet, vehicle1)
        expect("replayed packets", replay=3)

        before = _counts(plant)
        # Signed with the right key but older than the stream's last timestamp...
        stale = Sender(key1, link_id=1, timestamp=agent1.mav.signing.timestamp - 1000)
        sock.sendto(stale.setpoint(1, vx=9.0), vehicle1)
        # ...or a new stream that starts more than a minute in the past.
        old_stream = Sender(key1, link_id=9, timestamp=_signing_now() - 2 * _ONE_MINUTE)
        sock.sendto(old_stream.setpoint(1, vx=9.0), vehicle1)
        expect("old timestamps", replay=2)

        before = _counts(plant)
        sock.sendto(agent1.setpoint(1, vx=0.5), vehicle1)  # the rightful stream goes on
        expect("the rightful agent after the attacks", accepted=1)
    finally:
        sock.close()
