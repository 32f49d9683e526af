"""Foxglove-ready views of the ground truth: foxglove.SceneUpdate and foxglove.PosesInFrame.

The recorder derives them from swarm/<fleet>/plant/truth and writes them on the viz/ keys with
the official JSON schemas (copied into swarm/recording/foxglove_schemas/, names exactly
"foxglove.SceneUpdate" / "foxglove.PosesInFrame"), so a run opens in Foxglove's 3D panel as is.

Frame: Foxglove (like ROS) expects x forward/east, z up, so truth positions in world NED are
shown in frame "world" as ENU: (x, y, z) = (east, north, -down). Vehicles are spheres, the
design's edges are lines; both are coloured by the edge error e_k = ||z_k|| - (1 + s(t)) d_k*,
green at zero to red at `red_at_m` and beyond (a vehicle takes its worst incident edge).
"""

from __future__ import annotations

import json
import math
from functools import cache
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from swarm.errors import RecordingError
from swarm.formation import scaling
from swarm.messages import DesignRecord, TruthFrame
from swarm.net import keys

__all__ = [
    "SCENE_UPDATE",
    "POSES_IN_FRAME",
    "FRAME_ID",
    "schema_bytes",
    "load_schema",
    "scene_update",
    "poses_in_frame",
    "error_color",
    "encode_json",
    "VizBuilder",
]

SCENE_UPDATE = "foxglove.SceneUpdate"
POSES_IN_FRAME = "foxglove.PosesInFrame"
FRAME_ID = "world"
_SCHEMA_DIR = Path(__file__).resolve().parent / "foxglove_schemas"
_GREY = {"r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0}
_json = msgspec.json.Encoder()


@cache
def schema_bytes(name: str) -> bytes:
    """The official JSON schema of a Foxglove message, e.g. schema_bytes("foxglove.SceneUpdate")."""
    short = name.removeprefix("foxglove.")
    path = _SCHEMA_DIR / f"{short}.json"
    try:
        return path.read_bytes()
    except OSError:
        raise RecordingError(f"no Foxglove schema {name!r} in {_SCHEMA_DIR}") from None


def load_schema(name: str) -> dict[str, Any]:
    return json.loads(schema_bytes(name))


def encode_json(obj: dict[str, Any]) -> bytes:
    return _json.encode(obj)


def _time(stamp_ns: int) -> dict[str, int]:
    stamp_ns = max(int(stamp_ns), 0)
    return {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}


def _enu(position_ned: list[float]) -> dict[str, float]:
    n, e, d = (list(position_ned) + [0.0, 0.0, 0.0])[:3]
    return {"x": float(e), "y": float(n), "z": float(-d)}


def _orientation(yaw_ned_rad: float) -> dict[str, float]:
    # NED yaw turns clockwise from north about down; ENU heading turns anticlockwise from east.
    heading = math.pi / 2 - float(yaw_ned_rad)
    return {"x": 0.0, "y": 0.0, "z": math.sin(heading / 2), "w": math.cos(heading / 2)}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def error_color(error_m: float, red_at_m: float) -> dict[str, float]:
    """Green at 0 m, red at red_at_m and beyond, linear in between."""
    f = min(abs(float(error_m)) / red_at_m, 1.0) if red_at_m > 0 else 1.0
    return {"r": f, "g": 0.8 * (1.0 - f), "b": 0.1 * (1.0 - f), "a": 1.0}


def _edge_errors(truth: TruthFrame, design: DesignRecord) -> list[tuple[int, int, float]]:
    """(tail id, head id, e_k) for every design edge whose vehicles are in the frame."""
    pos = {v.id: np.asarray(v.position, dtype=float) for v in truth.vehicles}
    t = truth.t if truth.t is not None else 0.0
    factor = float(scaling.scale_of_t(design.scaling, t))
    out = []
    for edge in design.edges:
        if edge.tail in pos and edge.head in pos:
            length = float(np.linalg.norm(pos[edge.tail] - pos[edge.head]))
            out.append((edge.tail, edge.head, length - factor * edge.distance))
    return out


def scene_update(
    truth: TruthFrame,
    design: DesignRecord | None = None,
    *,
    red_at_m: float = 1.0,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """A foxglove.SceneUpdate (as a JSON-ready dict) of one truth frame.

    Without a design there are no edges and the vehicles are grey (no error is known).
    """
    stamp = _time(truth.stamp_ns)
    errors = _edge_errors(truth, design) if design is not None else []
    worst: dict[int, float] = {}
    for tail, head, err in errors:
        for ident in (tail, head):
            worst[ident] = max(worst.get(ident, 0.0), abs(err))
    size = 1.0
    if design is not None and design.edges:
        size = min(max(0.08 * min(e.distance for e in design.edges), 0.3), 2.0)
    spheres = []
    texts = []
    for v in truth.vehicles:
        color = error_color(worst[v.id], red_at_m) if v.id in worst else _GREY
        where = _enu(v.position)
        spheres.append(
            {
                "pose": {"position": where, "orientation": _orientation(v.yaw)},
                "size": {"x": size, "y": size, "z": size},
                "color": color,
            }
        )
        label = dict(where, z=where["z"] + size)
        texts.append(
            {
                "pose": {"position": label, "orientation": _IDENTITY},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": str(v.id),
            }
        )
    entity: dict[str, Any] = {
        "timestamp": stamp,
        "frame_id": frame_id,
        "id": "formation",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [{"key": "t", "value": "" if truth.t is None else f"{truth.t:.3f}"}],
        "spheres": spheres,
        "texts": texts,
        "lines": [],
    }
    if errors:
        pos = {v.id: v.position for v in truth.vehicles}
        points, colors = [], []
        for tail, head, err in errors:
            c = error_color(err, red_at_m)
            points += [_enu(pos[tail]), _enu(pos[head])]
            colors += [c, c]
        entity["lines"].append(
            {
                "type": 2,  # LINE_LIST: one segment per edge
                "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY},
                "thickness": 3.0,
                "scale_invariant": True,
                "points": points,
                "color": colors[0],
                "colors": colors,
                "indices": [],
            }
        )
    return {"deletions": [], "entities": [entity]}


def poses_in_frame(truth: TruthFrame, *, frame_id: str = FRAME_ID) -> dict[str, Any]:
    """A foxglove.PosesInFrame of every vehicle (ENU, ordered by vehicle id)."""
    return {
        "timestamp": _time(truth.stamp_ns),
        "frame_id": frame_id,
        "poses": [
            {"position": _enu(v.position), "orientation": _orientation(v.yaw)}
            for v in sorted(truth.vehicles, key=lambda v: v.id)
        ],
    }


class VizBuilder:
    """Turns truth frames into (key, payload) pairs for the viz channels, at most rate_hz.

    Throttled by the truth stamp, so it behaves the same live and on a recorded file.
    rate_hz <= 0 disables the extras.
    """

    def __init__(self, fleet: str, *, rate_hz: float = 10.0, red_at_m: float = 1.0) -> None:
        self.fleet = fleet
        self.design: DesignRecord | None = None
        self.red_at_m = red_at_m
        self._period_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
        self._enabled = rate_hz > 0
        self._next_ns: int | None = None

    def set_design(self, design: DesignRecord) -> None:
        self.design = design

    def from_truth(self, truth: TruthFrame) -> list[tuple[str, bytes]]:
        if not self._enabled:
            return []
        nxt = self._next_ns
        # A stamp far behind the schedule is a new run (or a replay): start over.
        if nxt is not None and nxt - 2 * self._period_ns <= truth.stamp_ns < nxt:
            return []
        self._next_ns = truth.stamp_ns + self._period_ns
        return [
            (
                keys.viz_scene(self.fleet),
                encode_json(scene_update(truth, self.design, red_at_m=self.red_at_m)),
            ),
            (keys.viz_poses(self.fleet), encode_json(poses_in_frame(truth))),
        ]
