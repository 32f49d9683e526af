"""Foxglove extras: generated messages validate against the official JSON schemas."""

from __future__ import annotations

import copy
import json
import math
from functools import cache
from pathlib import Path

import jsonschema
import pytest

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

SHARED = Path("/work/shared/foxglove-schemas")


def _strict(schema: dict) -> dict:
    """The official schema, with unknown properties forbidden at every level (catches typos
    that the official schema, which allows extra keys, would let through)."""
    out = copy.deepcopy(schema)

    def walk(node):
        if isinstance(node, dict):
            if node.get("type") == "object" and "properties" in node:
                node["additionalProperties"] = False
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(out)
    return out


@cache
def _validators(name: str) -> tuple[jsonschema.Draft7Validator, jsonschema.Draft7Validator]:
    schema = foxglove.load_schema(name)
    return jsonschema.Draft7Validator(schema), jsonschema.Draft7Validator(_strict(schema))


def validate_strictly(msg: dict, schema_name: str) -> None:
    official, strict = _validators(schema_name)
    official.validate(msg)
    strict.validate(msg)


def _design(rate: float = 0.0) -> DesignRecord:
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
        velocity=[0.0, 0.0],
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


def _truth(offset_m: float = 0.0, t: float | None = 1.0, stamp_ns: int = 1_500_000_123) -> TruthFrame:
    pos = [[0.0, 0.0], [15.0 + offset_m, 0.0], [15.0, 15.0], [0.0, 15.0]]
    return TruthFrame(
        stamp_ns=stamp_ns,
        t=t,
        vehicles=[
            TruthVehicle(id=i + 1, position=[p[0], p[1], -10.0], velocity=[0.0, 0.0, 0.0], yaw=0.3 * i)
            for i, p in enumerate(pos)
        ],
    )


def test_bundled_schemas_are_the_official_ones():
    for name in ("SceneUpdate", "PosesInFrame", "FrameTransform"):
        bundled = foxglove.schema_bytes(f"foxglove.{name}")
        assert json.loads(bundled)["title"] == f"foxglove.{name}"
        if SHARED.exists():
            assert bundled == (SHARED / f"{name}.json").read_bytes()


def test_scene_update_validates_and_colours_by_error():
    design = _design()
    msg = foxglove.scene_update(_truth(offset_m=0.5), design, red_at_m=1.0)
    validate_strictly(msg, foxglove.SCENE_UPDATE)
    entity = msg["entities"][0]
    assert entity["timestamp"] == {"sec": 1, "nsec": 500_000_123}
    assert len(entity["spheres"]) == 4 and len(entity["texts"]) == 4
    line = entity["lines"][0]
    assert line["type"] == 2 and len(line["points"]) == len(line["colors"]) == 10
    # edge 1-2 is 0.5 m long: half way to red; edge 3-4 is exact: green
    assert line["colors"][0]["r"] == pytest.approx(0.5)
    assert line["colors"][6] == foxglove.error_color(0.0, 1.0)
    assert foxglove.error_color(0.0, 1.0)["r"] == 0.0 and foxglove.error_color(3.0, 1.0)["r"] == 1.0
    # ENU: x = east, y = north, z = up
    assert entity["spheres"][1]["pose"]["position"] == {"x": 0.0, "y": 15.5, "z": 10.0}


def test_scene_uses_the_scaled_desired_distance():
    design = _design(rate=0.1)  # d(t) = (1 + 0.1 t) d*: at t = 1 the 15 m sides want 16.5 m
    msg = foxglove.scene_update(_truth(offset_m=1.5, t=1.0), design, red_at_m=1.0)
    assert msg["entities"][0]["lines"][0]["colors"][0]["r"] == pytest.approx(0.0, abs=1e-9)


def test_scene_without_design_has_grey_vehicles_and_no_edges():
    msg = foxglove.scene_update(_truth(t=None), None)
    validate_strictly(msg, foxglove.SCENE_UPDATE)
    entity = msg["entities"][0]
    assert entity["lines"] == [] and entity["spheres"][0]["color"]["g"] == 0.6


def test_poses_in_frame_validate_with_unit_quaternions():
    msg = foxglove.poses_in_frame(_truth())
    validate_strictly(msg, foxglove.POSES_IN_FRAME)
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
    validate_strictly(json.loads(first[0][1]), foxglove.SCENE_UPDATE)
    assert viz.from_truth(_truth(stamp_ns=0))  # stamps went far back: a new run
    assert foxglove.VizBuilder("f", rate_hz=0).from_truth(_truth()) == []


def test_strict_validation_catches_a_misspelt_field():
    msg = foxglove.poses_in_frame(_truth())
    msg["poses"][0]["orientaton"] = msg["poses"][0].pop("orientation")
    with pytest.raises(jsonschema.ValidationError):
        validate_strictly(msg, foxglove.POSES_IN_FRAME)
