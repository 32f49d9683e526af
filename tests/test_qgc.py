"""QGroundControl's view of a run: a MAVLink client on the plant's ground-station port (as QGC
listens on UDP 14550) sees every vehicle by its system id, with its position and flight mode,
and can talk back to each vehicle."""

from __future__ import annotations

import os
import time
from contextlib import ExitStack

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sitl_plant.testing import PlantProcess, free_udp_base  # noqa: E402
from swarm.mavlink import px4  # noqa: E402

pytestmark = pytest.mark.slow
mavlink = mavutil.mavlink
N = 3


def test_a_ground_station_sees_every_vehicle_with_position_and_mode(tmp_path):
    base = free_udp_base(2 * N + 1)
    gcs_port = base + 2 * N
    with ExitStack() as stack:
        plant = PlantProcess(
            [
                "--vehicles", str(N), "--fleet", "qgc",
                "--agent-port-base", str(base), "--plant-port-base", str(base + N),
                "--gcs-port", str(gcs_port), "--status-interval-s", "0", "--no-zenoh",
            ],
            tmp_path / "plant.log",
        )
        stack.callback(plant.stop)
        plant.start()
        # What QGroundControl does: listen on the GCS port, sort traffic by system id.
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255)
        stack.callback(gcs.close)
        heartbeats: dict[int, object] = {}
        positions: dict[int, object] = {}
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and (len(heartbeats) < N or len(positions) < N):
            msg = gcs.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=1)
            if msg is None:
                continue
            target = heartbeats if msg.get_type() == "HEARTBEAT" else positions
            target[msg.get_srcSystem()] = msg
        assert set(heartbeats) == set(positions) == set(range(1, N + 1))
        homes = plant.ready["home_ned_m"]
        for sysid in range(1, N + 1):
            hb = heartbeats[sysid]
            assert hb.get_srcComponent() == 1 and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR or hb.type > 0
            assert px4.mode_name(hb.custom_mode)  # a PX4 mode QGC can name
            pos = positions[sysid]
            assert pos.lat != 0 and pos.lon != 0
            assert abs(pos.relative_alt) < 1000  # landed at home: about 0 mm above it
        lats = {positions[s].lat for s in positions}
        assert len(lats) > 1 or len({positions[s].lon for s in positions}) > 1  # distinct homes
        assert len(homes) == N

        # ... and talks back from its own port: a command to vehicle 2, sent to the address
        # system 2 sends from (as QGC answers each vehicle), is acknowledged by system 2.
        packer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        request = packer.command_long_encode(
            2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0,
        )
        acked = False
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not acked:
            gcs.port.sendto(request.pack(packer), ("127.0.0.1", base + N + 1))
            msg = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=1)
            acked = (
                msg is not None
                and msg.get_srcSystem() == 2
                and msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE
            )
        assert acked
