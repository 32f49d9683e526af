"""The plant honours MAV_CMD_SET_MESSAGE_INTERVAL per vehicle and message, as PX4 does, and
the bridge asks for what it uses at the rate it uses it (issue 14)."""

from __future__ import annotations

import os
import time
from contextlib import ExitStack

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sitl_plant.testing import MavClient, PlantProcess, free_udp_base  # noqa: E402
from swarm.mavlink.link import VehicleLink  # noqa: E402

pytestmark = pytest.mark.slow
mavlink = mavutil.mavlink
LOCAL, GLOBAL, ATTITUDE = 32, 33, 30


def _plant(stack: ExitStack, tmp_path, fleet: str, n: int) -> int:
    base = free_udp_base(2 * n + 2)
    plant = PlantProcess(
        ["--vehicles", str(n), "--fleet", fleet, "--agent-port-base", str(base),
         "--plant-port-base", str(base + n), "--gcs-port", "0", "--status-interval-s", "0",
         "--no-zenoh"],
        tmp_path / "plant.log",
    )
    stack.callback(plant.stop)
    plant.start()
    return base


def _record(c: MavClient, seconds: float) -> dict[str, list[int]]:
    c.pump(0.0)  # what queued before: not part of the window
    c.received.clear()
    c.recording = True
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        c.pump(0.02)
    c.recording = False
    out: dict[str, list[int]] = {}
    for ns, m in c.received:
        out.setdefault(m.get_type(), []).append(ns)
    return out


def test_intervals_per_vehicle_and_message(tmp_path, fleet):
    with ExitStack() as stack:
        base = _plant(stack, tmp_path, fleet, 2)
        c1 = stack.enter_context(MavClient(base, 1))
        c2 = stack.enter_context(MavClient(base + 1, 2))
        c1.wait("HEARTBEAT", timeout_s=10)
        c2.wait("HEARTBEAT", timeout_s=10)
        ok = mavlink.MAV_RESULT_ACCEPTED
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, LOCAL, 50_000) == ok  # 20 Hz
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, GLOBAL, 1_000_000) == ok  # 1 Hz
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE, -1) == ok  # off
        c1.pump(0.2)
        one, two = _record(c1, 3.0), _record(c2, 2.0)
        assert 57 <= len(one["LOCAL_POSITION_NED"]) <= 63, len(one["LOCAL_POSITION_NED"])
        assert 2 <= len(one.get("GLOBAL_POSITION_INT", [])) <= 4
        assert "ATTITUDE" not in one
        gaps_ms = np.diff(one["LOCAL_POSITION_NED"]) / 1e6
        assert abs(float(np.median(gaps_ms)) - 50.0) < 5.0, gaps_ms
        # the other vehicle keeps the plant's default (50 Hz) streams
        for kind in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE"):
            assert 90 <= len(two[kind]) <= 110, (kind, len(two[kind]))
        # 0: back to the default rate
        assert c1.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, ATTITUDE, 0) == ok
        c1.pump(0.2)
        assert 90 <= len(_record(c1, 2.0)["ATTITUDE"]) <= 110


def test_the_link_asks_for_the_control_rate(tmp_path, fleet):
    with ExitStack() as stack:
        base = _plant(stack, tmp_path, fleet, 1)
        link = stack.enter_context(
            VehicleLink(f"udpin:127.0.0.1:{base}", out=("127.0.0.1", base + 1), system_id=1)
        )
        link.wait_heartbeat(timeout_s=10)
        link.wait_state(timeout_s=10)
        link.stream_for_control(25.0)
        time.sleep(0.3)
        before = dict(link.stats.by_type)
        time.sleep(2.0)
        got = {k: link.stats.by_type.get(k, 0) - before.get(k, 0) for k in link.stats.by_type}
        assert 45 <= got["LOCAL_POSITION_NED"] <= 55, got
        assert 45 <= got["ATTITUDE"] <= 55, got
        assert 1 <= got["GLOBAL_POSITION_INT"] <= 3, got
