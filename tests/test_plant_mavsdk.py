"""A standard ground client works against the plant unchanged: MAVSDK (the native `mavsdk`
4.x binding, libcmavsdk in-process; it binds the UDP port itself, so the test gives it the
vehicle's agent port from a free range)."""

from __future__ import annotations

import asyncio
import time
from contextlib import ExitStack

import pytest

from sitl_plant.testing import PlantProcess, free_udp_base

mavsdk = pytest.importorskip("mavsdk.asyncio")

pytestmark = pytest.mark.slow


async def _fly(port: int) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    out: dict = {}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        out["system_id"] = await system.get_system_id()
        telemetry = TelemetryAsync(system)
        action = ActionAsync(system)
        offboard = OffboardAsync(system)
        deadline = time.monotonic() + 20
        health = None
        while time.monotonic() < deadline:
            health = await telemetry.health()
            if health.is_armable and health.is_home_position_ok and health.is_global_position_ok:
                break
            await asyncio.sleep(0.2)
        out["health"] = health
        out["home"] = await telemetry.home()
        await action.arm()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not await telemetry.armed():
            await asyncio.sleep(0.05)
        out["armed"] = await telemetry.armed()
        start = await telemetry.position_velocity_ned()
        await offboard.set_velocity_ned(VelocityNedYaw(1.0, -0.5, 0.0, 0.0))
        await offboard.start()
        await asyncio.sleep(1.5)
        out["flight_mode"] = await telemetry.flight_mode()
        end = await telemetry.position_velocity_ned()
        out["start"] = start
        out["end"] = end
        await offboard.stop()
        # The mode reaches MAVSDK with the next heartbeat: wait for it (a stalled machine delays
        # it), up to 5 s.
        deadline = time.monotonic() + 5.0
        out["after_stop"] = await telemetry.flight_mode()
        while out["after_stop"].name != "HOLD" and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
            out["after_stop"] = await telemetry.flight_mode()
    return out


def test_mavsdk_arms_and_flies_offboard(tmp_path):
    base = free_udp_base(4)
    with ExitStack() as stack:
        plant = PlantProcess(
            [
                "--vehicles", "1", "--fleet", f"mavsdk{base}", "--no-zenoh",
                "--agent-port-base", str(base), "--plant-port-base", str(base + 1), "--gcs-port", "0",
                "--status-interval-s", "0",
            ],
            tmp_path / "plant.log",
        )
        stack.callback(plant.stop)
        plant.start()
        out = asyncio.run(asyncio.wait_for(_fly(base), timeout=60))
        status = plant.status()
    h = out["health"]
    assert out["system_id"] == 1
    assert h.is_armable and h.is_home_position_ok and h.is_global_position_ok and h.is_local_position_ok
    assert abs(out["home"].latitude_deg - 47.397742) < 1e-6
    assert out["armed"]
    assert out["flight_mode"].name == "OFFBOARD"
    assert out["after_stop"].name == "HOLD"
    v = out["end"].velocity
    assert (v.north_m_s, v.east_m_s, v.down_m_s) == pytest.approx((1.0, -0.5, 0.0), abs=1e-6)
    dn = out["end"].position.north_m - out["start"].position.north_m
    de = out["end"].position.east_m - out["start"].position.east_m
    assert dn > 0.5 and de < -0.25 and abs(de / dn + 0.5) < 0.05
    # MAVSDK's set_velocity_ned mask (velocity + yaw, 2503) is accepted: nothing refused.
    assert status["setpoints_refused"] == 0 and status["counters"]["setpoints_accepted"] > 10
