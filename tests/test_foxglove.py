"""Foxglove extras: the foxglove-sdk's typed messages, decoded with the schemas the recording
carries (as a Foxglove viewer decodes them)."""

from __future__ import annotations

import math

import msgspec
import pytest
from foxglove.messages import PosesInFrame, SceneUpdate
from foxglove_client import decode_protobuf

from swarm.messages import (
    DesignEdge,
    DesignRecord,
    MuComponents,
    ScalingConstantRate,
    TruthFrame,
    TruthVehicle,
)
from swarm.net import keys
from swarm.recording import foxglove
from swarm.recording.mcap_io import channel_format, schema_for_key


def _design(rate: float = 0.0, velocity: tuple[float, float] = (0.0, 0.0)) -> DesignRecord:
    pos = [[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]]
    edges = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
    mz = MuComponents()
    return DesignRecord(
        fleet="f",
        scenario="sq",
        stamp_ns=0,
        dims=2,
        positions=pos,
        gain=5.0,
        velocity=list(velocity),
        angular_velocity=0.0,
        scaling=ScalingConstantRate(rate=rate),
        edges=[
            DesignEdge(
                id=k,
                tail=a,
                head=b,
                distance=math.dist(pos[a - 1], pos[b - 1]),
                mu=mz,
                mu_tilde=mz,
            )
            for k, (a, b) in enumerate(edges, start=1)
        ],
    )


def _truth(
    offset_m: float = 0.0, t: float | None = 1.0, stamp_ns: int = 1_500_000_123
) -> TruthFrame:
    pos = [[0.0, 0.0], [15.0 + offset_m, 0.0], [15.0, 15.0], [0.0, 15.0]]
    return TruthFrame(
        stamp_ns=stamp_ns,
        t=t,
        vehicles=[
            TruthVehicle(
                id=i + 1, position=[p[0], p[1], -10.0], velocity=[0.0, 0.0, 0.0], yaw=0.3 * i
            )
            for i, p in enumerate(pos)
        ],
    )


def decoded(msg) -> dict:
    """The message as a viewer sees it: encoded by the SDK, decoded with the recorded schema."""
    name = foxglove.SCENE_UPDATE if isinstance(msg, SceneUpdate) else foxglove.POSES_IN_FRAME
    key = keys.viz_scene("f") if name == foxglove.SCENE_UPDATE else keys.viz_poses("f")
    fmt = channel_format(key)
    return decode_protobuf(fmt.schema_name, fmt.schema_data, msg.encode())


def _entities(msg) -> dict[str, dict]:
    return {e["id"]: e for e in decoded(msg)["entities"]}


def test_viz_channels_carry_the_sdk_schemas():
    for key, sdk in ((keys.viz_scene("f"), SceneUpdate), (keys.viz_poses("f"), PosesInFrame)):
        fmt = channel_format(key)
        schema = sdk.get_schema()
        assert fmt.schema_name == schema.name and fmt.schema_name.startswith("foxglove.")
        assert fmt.schema_encoding == fmt.message_encoding == "protobuf"
        assert fmt.schema_data == bytes(schema.data)
        assert schema_for_key(key) == (fmt.schema_name, fmt.schema_data)
    own = channel_format(keys.agent_state("f", 1))
    assert (own.schema_encoding, own.message_encoding) == ("jsonschema", "json")


def test_scene_has_an_entity_per_vehicle_and_edge_coloured_by_error():
    design = _design()
    entities = _entities(foxglove.scene_update(_truth(offset_m=0.5), design, red_at_m=1.0))
    assert {f"vehicle/{i}" for i in range(1, 5)} | {f"edge/{k}" for k in range(1, 6)} <= set(
        entities
    )
    assert set(entities) - {f"vehicle/{i}" for i in range(1, 5)} - {
        f"edge/{k}" for k in range(1, 6)
    } == {
        "centroid",
        "panel",
    }
    vehicle = entities["vehicle/2"]
    assert vehicle["timestamp"] == "1970-01-01T00:00:01.500000123Z"  # google.protobuf.Timestamp
    # ENU: x = east, y = north, z = up
    assert vehicle["spheres"][0]["pose"]["position"] == {"x": 0.0, "y": 15.5, "z": 10.0}
    # edge 1-2 is 0.5 m long: half way to red; edge 4-3 (edge 4) is exact: green
    assert entities["edge/1"]["lines"][0]["color"]["r"] == pytest.approx(0.5)
    assert entities["edge/4"]["lines"][0]["color"]["r"] == pytest.approx(0.0)
    assert len(entities["edge/1"]["lines"][0]["points"]) == 2
    assert foxglove.error_rgba(0.0, 1.0)[0] == 0.0 and foxglove.error_rgba(3.0, 1.0)[0] == 1.0
    # every vehicle has a heading arrow; no control report yet, so no commanded velocity
    assert all(len(entities[f"vehicle/{i}"]["arrows"]) == 1 for i in range(1, 5))
    panel = entities["panel"]["texts"][0]["text"]
    assert "phase waiting" in panel and "max |e| 0.500 m" in panel


def test_scene_uses_the_scaled_desired_distance():
    design = _design(rate=0.1)  # d(t) = (1 + 0.1 t) d*: at t = 1 the 15 m sides want 16.5 m
    entities = _entities(foxglove.scene_update(_truth(offset_m=1.5, t=1.0), design, red_at_m=1.0))
    assert entities["edge/1"]["lines"][0]["color"]["r"] == pytest.approx(0.0, abs=1e-6)


def test_scene_without_design_has_grey_vehicles_and_no_edges():
    entities = _entities(foxglove.scene_update(_truth(t=None), None))
    assert not any(name.startswith("edge/") for name in entities)
    assert entities["vehicle/1"]["spheres"][0]["color"]["g"] == pytest.approx(0.6)


def test_holding_and_lost_agents_are_marked_and_commands_drawn():
    viz = foxglove.VizBuilder("f", rate_hz=10.0)
    viz.set_design(_design())
    t0 = 10_000_000_000
    status = keys.agent_status  # only for the message kind names below
    assert status("f", 1)
    from swarm.messages import AgentStatus, ControlReport, FleetCommand

    def enc(obj) -> bytes:
        return msgspec.json.encode(obj)

    viz.observe(FleetCommand, enc({"cmd_id": "c", "kind": "start", "issued_ns": 1}), t0)
    for i in (1, 2, 3):
        viz.observe(AgentStatus, enc({"agent_id": i, "stamp_ns": 1, "state": "running"}), t0)
    viz.observe(AgentStatus, enc({"agent_id": 3, "stamp_ns": 1, "state": "holding"}), t0)
    # agent 1 flies north at 2 m/s with heading 0 (body forward = north)
    viz.observe(
        ControlReport,
        enc({"agent_id": 1, "command_body_m_s": [2.0, 0.0, 0.0], "holding": False}),
        t0,
    )
    viz.observe(AgentStatus, b"garbage", t0)  # ignored here, never raised
    viz.observe(
        AgentStatus, enc({"agent_id": 4, "stamp_ns": 1, "state": "running"}), t0 - 5 * 10**9
    )
    out = dict(viz.from_truth(_truth(stamp_ns=t0), recv_ns=t0))
    entities = _entities(out[keys.viz_scene("f")])
    marks = {
        i: {m["key"]: m["value"] for m in entities[f"vehicle/{i}"]["metadata"]}["mark"]
        for i in range(1, 5)
    }
    assert marks == {1: "", 2: "", 3: "holding", 4: "lost"}  # 4: silent for 5 s
    assert "holding" in entities["vehicle/3"]["texts"][0]["text"]
    assert entities["vehicle/4"]["spheres"][0]["color"] == {"r": 0.9, "g": 0.0, "b": 0.9, "a": 1.0}
    arrows = entities["vehicle/1"]["arrows"]
    assert len(arrows) == 2  # heading and commanded velocity
    cmd = arrows[1]
    assert cmd["shaft_length"] + cmd["head_length"] == pytest.approx(2.0)  # 2 m/s drawn over 1 s
    q = cmd["pose"]["orientation"]  # pointing north = ENU +y: yaw +90 deg
    assert 2 * math.atan2(q.get("z", 0.0), q.get("w", 0.0)) == pytest.approx(math.pi / 2)
    panel = entities["panel"]["texts"][0]["text"]
    assert "phase running" in panel and "1 holding" in panel and "3 running" in panel


def test_centroid_shows_the_designed_velocity_in_the_formation_attitude():
    design = _design(velocity=(1.0, 0.0))  # body x = the scenario's x = north at the design shape
    entities = _entities(foxglove.scene_update(_truth(), design))
    arrow = entities["centroid"]["arrows"][0]
    q = arrow["pose"]["orientation"]
    assert 2 * math.atan2(q.get("z", 0.0), q.get("w", 0.0)) == pytest.approx(math.pi / 2, abs=1e-6)
    assert entities["centroid"]["spheres"][0]["pose"]["position"]["x"] == pytest.approx(7.5 + 0.0)
    # the same shape turned by 90 deg (north -> east): the designed velocity turns with it
    turned = TruthFrame(
        stamp_ns=1,
        t=1.0,
        vehicles=[
            TruthVehicle(id=i + 1, position=[-p[1], p[0], -10.0], velocity=[0, 0, 0], yaw=0.0)
            for i, p in enumerate([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
        ],
    )
    arrow = _entities(foxglove.scene_update(turned, design))["centroid"]["arrows"][0]
    q = arrow["pose"]["orientation"]
    assert 2 * math.atan2(q.get("z", 0.0), q.get("w", 0.0)) == pytest.approx(0.0, abs=1e-6)


def test_poses_in_frame_decode_with_unit_quaternions():
    msg = decoded(foxglove.poses_in_frame(_truth()))
    assert msg["frame_id"] == foxglove.FRAME_ID
    assert [p["position"]["y"] for p in msg["poses"]] == [0.0, 15.0, 15.0, 0.0]
    for pose in msg["poses"]:
        q = pose["orientation"]
        assert math.isclose(sum(v * v for v in q.values()), 1.0)
    # yaw 0 (north) in NED is heading +90 deg from east in ENU
    q0 = msg["poses"][0]["orientation"]
    assert math.isclose(2 * math.atan2(q0["z"], q0["w"]), math.pi / 2)


def test_viz_builder_throttles_by_stamp_and_restarts_on_a_new_run():
    viz = foxglove.VizBuilder("f", rate_hz=10.0)
    viz.set_design(_design())
    out = [viz.from_truth(_truth(stamp_ns=k * 20_000_000)) for k in range(50)]  # 1 s at 50 Hz
    assert sum(1 for o in out if o) == 10
    first = next(o for o in out if o)
    assert [k for k, _ in first] == [keys.viz_scene("f"), keys.viz_poses("f")]
    assert isinstance(first[0][1], SceneUpdate) and isinstance(first[1][1], PosesInFrame)
    assert viz.from_truth(_truth(stamp_ns=0))  # stamps went far back: a new run
    assert foxglove.VizBuilder("f", rate_hz=0).from_truth(_truth()) == []
