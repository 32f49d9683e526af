"""Foxglove views of a run: foxglove.SceneUpdate and foxglove.PosesInFrame, built with the SDK.

The recorder (and the live view, swarm/recording/live.py) derive them from what crosses the
wire and write them on the viz/ keys as the foxglove-sdk's typed messages (protobuf, with the
SDK's schemas by their exact names "foxglove.SceneUpdate" / "foxglove.PosesInFrame"), so a run
opens in Foxglove's 3D panel as is. The project's own messages keep their JSON schemas.

What the scene shows (one SceneUpdate per throttled truth frame):
- one entity per vehicle ("vehicle/<id>"): a sphere coloured by its worst incident edge error,
  a heading arrow, its commanded velocity as an arrow (from its latest control report, rotated
  from its body frame by its heading), and a label; a holding agent is amber and labelled
  "holding", a lost one (status "error", or nothing heard for LOST_AFTER_S) magenta and labelled;
- one entity per design edge ("edge/<k>"): a line coloured by e_k = ||z_k|| - (1 + s(t)) d_k*,
  green at zero to red at `red_at_m` and beyond;
- "centroid": the formation's centroid and its designed velocity (the design's body-frame
  velocity rotated by the formation's attitude, fitted to the truth);
- "panel": a text panel with the fleet phase, the max edge error and the agents' state counts.

Frame: Foxglove (like ROS) expects x east, z up, so world NED positions are shown in frame
"world" as ENU: (x, y, z) = (east, north, -down).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import msgspec
import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    Duration,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from swarm.formation import scaling
from swarm.formation.control import ned_from_body
from swarm.messages import DesignRecord, TruthFrame
from swarm.net import keys

__all__ = [
    "SCENE_UPDATE",
    "POSES_IN_FRAME",
    "FRAME_ID",
    "LOST_AFTER_S",
    "SDK_TYPES",
    "FleetView",
    "scene_update",
    "poses_in_frame",
    "error_rgba",
    "VizBuilder",
]

SCENE_UPDATE = "foxglove.SceneUpdate"
POSES_IN_FRAME = "foxglove.PosesInFrame"
SDK_TYPES: dict[str, Any] = {SCENE_UPDATE: SceneUpdate, POSES_IN_FRAME: PosesInFrame}
FRAME_ID = "world"
LOST_AFTER_S = 1.5  # no status or control report from an agent for this long: lost
_GREY = (0.6, 0.6, 0.6, 1.0)
_AMBER = (1.0, 0.65, 0.0, 1.0)
_MAGENTA = (0.9, 0.0, 0.9, 1.0)
_WHITE = (1.0, 1.0, 1.0, 1.0)
_CYAN = (0.0, 0.8, 1.0, 1.0)
_NS = 1_000_000_000


class _StatusHead(msgspec.Struct):
    agent_id: int
    state: str
    stamp_ns: int = 0


class _ControlHead(msgspec.Struct):
    agent_id: int
    command_body_m_s: list[float] = []
    holding: bool = False
    t_s: float | None = None


class _CommandHead(msgspec.Struct):
    kind: str


_status_decoder = msgspec.json.Decoder(_StatusHead)
_control_decoder = msgspec.json.Decoder(_ControlHead)
_command_decoder = msgspec.json.Decoder(_CommandHead)
_PHASES = {"start": "running", "hold": "holding", "resume": "running", "stop": "stopped"}


class FleetView:
    """What the scene knows about the agents beyond the truth: state, holding, last command.

    Fed with raw payloads (a partial decode; what does not decode is ignored here, the recorder
    counts it). Times are receive times in ns, compared with the truth frames' receive times.
    """

    def __init__(self) -> None:
        self.state: dict[int, str] = {}
        self.holding: dict[int, bool] = {}
        self.command_body_m_s: dict[int, list[float]] = {}
        self.heard_ns: dict[int, int] = {}
        self.phase = "waiting"

    def status(self, payload: bytes, recv_ns: int) -> None:
        try:
            head = _status_decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            return
        self.state[head.agent_id] = head.state
        self.heard_ns[head.agent_id] = recv_ns

    def control(self, payload: bytes, recv_ns: int) -> None:
        try:
            head = _control_decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            return
        self.holding[head.agent_id] = head.holding
        if len(head.command_body_m_s) == 3 and all(map(math.isfinite, head.command_body_m_s)):
            self.command_body_m_s[head.agent_id] = head.command_body_m_s
        self.heard_ns[head.agent_id] = recv_ns

    def command(self, payload: bytes) -> None:
        try:
            head = _command_decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
            return
        self.phase = _PHASES.get(head.kind, self.phase)

    def mark(self, agent_id: int, now_ns: int | None) -> str:
        """ "lost", "holding" or "" for one agent at receive time now_ns."""
        state = self.state.get(agent_id, "")
        heard = self.heard_ns.get(agent_id)
        silent = now_ns is not None and heard is not None and now_ns - heard > LOST_AFTER_S * _NS
        if state == "error" or silent:
            return "lost"
        if state == "holding" or self.holding.get(agent_id, False):
            return "holding"
        return ""

    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(self.state.values()).items()))


def _time(stamp_ns: int) -> Timestamp:
    stamp_ns = max(int(stamp_ns), 0)
    return Timestamp(stamp_ns // _NS, stamp_ns % _NS)


def _ned3(position_ned: list[float] | np.ndarray) -> np.ndarray:
    """A position as (3,) NED, short vectors padded with zeros (as the plant's 2D frames)."""
    return np.asarray((list(position_ned) + [0.0, 0.0, 0.0])[:3], dtype=float)


def _enu(position_ned: list[float] | np.ndarray) -> tuple[float, float, float]:
    n, e, d = _ned3(position_ned)
    return float(e), float(n), float(-d)


def _vec(xyz: tuple[float, float, float]) -> Vector3:
    return Vector3(x=xyz[0], y=xyz[1], z=xyz[2])


def _point(xyz: tuple[float, float, float]) -> Point3:
    return Point3(x=xyz[0], y=xyz[1], z=xyz[2])


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _quat_yaw_pitch(yaw: float, pitch: float) -> Quaternion:
    """Rotation about z by yaw, then about the new y by pitch (ENU; an arrow points along +x)."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return Quaternion(x=-sy * sp, y=cy * sp, z=sy * cp, w=cy * cp)


def _heading_quat(yaw_ned_rad: float) -> Quaternion:
    # NED yaw turns clockwise from north about down; ENU heading turns anticlockwise from east.
    return _quat_yaw_pitch(math.pi / 2 - float(yaw_ned_rad), 0.0)


def _direction_quat(v_enu: tuple[float, float, float]) -> Quaternion:
    x, y, z = v_enu
    return _quat_yaw_pitch(math.atan2(y, x), -math.atan2(z, math.hypot(x, y)))


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _pose(xyz: tuple[float, float, float], q: Quaternion = _IDENTITY) -> Pose:
    return Pose(position=_vec(xyz), orientation=q)


def error_rgba(error_m: float, red_at_m: float) -> tuple[float, float, float, float]:
    """Green at 0 m, red at red_at_m and beyond, linear in between."""
    f = min(abs(float(error_m)) / red_at_m, 1.0) if red_at_m > 0 else 1.0
    return (f, 0.8 * (1.0 - f), 0.1 * (1.0 - f), 1.0)


def _edge_errors(truth: TruthFrame, design: DesignRecord) -> list[tuple[int, int, int, float]]:
    """(edge id, tail id, head id, e_k) for every design edge whose vehicles are in the frame."""
    pos = {v.id: np.asarray(v.position, dtype=float) for v in truth.vehicles}
    t = truth.t if truth.t is not None else 0.0
    factor = float(scaling.scale_of_t(design.scaling, t))
    out = []
    for edge in design.edges:
        if edge.tail in pos and edge.head in pos:
            length = float(np.linalg.norm(pos[edge.tail] - pos[edge.head]))
            out.append((edge.id, edge.tail, edge.head, length - factor * edge.distance))
    return out


def _scenario_coords(position_ned: np.ndarray, dims: int) -> np.ndarray:
    """World NED -> scenario axes (x north, y east, 3D z up)."""
    if dims == 2:
        return position_ned[:, :2]
    return np.stack([position_ned[:, 0], position_ned[:, 1], -position_ned[:, 2]], axis=1)


def _designed_velocity_ned(truth: TruthFrame, design: DesignRecord) -> np.ndarray | None:
    """The design's body-frame centroid velocity in world NED: rotated by the attitude that best
    maps the desired shape onto the truth (Kabsch). None if the shape cannot be fitted."""
    v_body = np.asarray(design.velocity, dtype=float)
    dims = design.dims
    if v_body.shape != (dims,) or not np.any(v_body):
        return None
    ids = [v.id for v in truth.vehicles if 1 <= v.id <= len(design.positions)]
    if len(ids) < 2:
        return None
    by_id = {v.id: v for v in truth.vehicles}
    desired = np.asarray([design.positions[i - 1] for i in ids], dtype=float)[:, :dims]
    actual = _scenario_coords(np.asarray([_ned3(by_id[i].position) for i in ids]), dims)
    a = desired - desired.mean(axis=0)
    b = actual - actual.mean(axis=0)
    with np.errstate(all="ignore"):
        cov = b.T @ a
    if not np.all(np.isfinite(cov)):
        return None
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    fix = np.eye(dims)
    fix[-1, -1] = d
    rot = u @ fix @ vt
    v = rot @ v_body
    return np.array([v[0], v[1], 0.0]) if dims == 2 else np.array([v[0], v[1], -v[2]])


def _vehicle_size(design: DesignRecord | None) -> float:
    if design is not None and design.edges:
        return min(max(0.08 * min(e.distance for e in design.edges), 0.3), 2.0)
    return 1.0


def _arrow(start: tuple[float, float, float], v_enu: np.ndarray, rgba, scale_s: float, size: float):
    length = float(np.linalg.norm(v_enu)) * scale_s
    if length < 1e-6:
        return None
    head = min(0.4 * size, 0.5 * length)
    return ArrowPrimitive(
        pose=_pose(start, _direction_quat(tuple(v_enu))),
        shaft_length=length - head,
        shaft_diameter=0.12 * size,
        head_length=head,
        head_diameter=0.3 * size,
        color=_color(rgba),
    )


def scene_update(
    truth: TruthFrame,
    design: DesignRecord | None = None,
    *,
    fleet: FleetView | None = None,
    now_ns: int | None = None,
    red_at_m: float = 1.0,
    frame_id: str = FRAME_ID,
) -> SceneUpdate:
    """The SceneUpdate of one truth frame (entities described in the module docstring).

    Without a design there are no edges and the vehicles are grey (no error is known); without
    a FleetView no vehicle is marked and no commanded velocity is drawn. now_ns is the receive
    time of the frame, for the lost-agent check.
    """
    stamp = _time(truth.stamp_ns)
    fleet = fleet if fleet is not None else FleetView()
    errors = _edge_errors(truth, design) if design is not None else []
    worst: dict[int, float] = {}
    for _k, tail, head, err in errors:
        for ident in (tail, head):
            worst[ident] = max(worst.get(ident, 0.0), abs(err))
    size = _vehicle_size(design)
    forever = Duration(0, 0)

    def entity(ident: str, **primitives: Any) -> SceneEntity:
        return SceneEntity(
            timestamp=stamp, frame_id=frame_id, id=ident, lifetime=forever, **primitives
        )

    entities = []
    for v in sorted(truth.vehicles, key=lambda v: v.id):
        where = _enu(v.position)
        mark = fleet.mark(v.id, now_ns)
        if mark == "lost":
            rgba = _MAGENTA
        elif mark == "holding":
            rgba = _AMBER
        else:
            rgba = error_rgba(worst[v.id], red_at_m) if v.id in worst else _GREY
        heading = math.pi / 2 - float(v.yaw)
        arrows = [
            _arrow(
                where,
                np.array([math.cos(heading), math.sin(heading), 0.0]),
                _WHITE,
                2.0 * size,
                size,
            )
        ]
        cmd = fleet.command_body_m_s.get(v.id)
        if cmd is not None:
            cmd_enu = np.asarray(_enu(ned_from_body(np.asarray(cmd, dtype=float), float(v.yaw))))
            arrows.append(_arrow(where, cmd_enu, _CYAN, 1.0, size))
        label = str(v.id) + (f" {mark}" if mark else "")
        entities.append(
            entity(
                f"vehicle/{v.id}",
                metadata=[
                    KeyValuePair(key="mark", value=mark),
                    KeyValuePair(key="state", value=fleet.state.get(v.id, "")),
                ],
                spheres=[
                    SpherePrimitive(
                        pose=_pose(where, _heading_quat(v.yaw)),
                        size=Vector3(x=size, y=size, z=size),
                        color=_color(rgba),
                    )
                ],
                arrows=[a for a in arrows if a is not None],
                texts=[
                    TextPrimitive(
                        pose=_pose((where[0], where[1], where[2] + size)),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=_color(_WHITE),
                        text=label,
                    )
                ],
            )
        )
    pos = {v.id: v.position for v in truth.vehicles}
    for k, tail, head, err in errors:
        rgba = error_rgba(err, red_at_m)
        entities.append(
            entity(
                f"edge/{k}",
                metadata=[KeyValuePair(key="error_m", value=f"{err:.4f}")],
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineList,
                        pose=_pose((0.0, 0.0, 0.0)),
                        thickness=3.0,
                        scale_invariant=True,
                        points=[_point(_enu(pos[tail])), _point(_enu(pos[head]))],
                        color=_color(rgba),
                    )
                ],
            )
        )
    if truth.vehicles:
        with np.errstate(all="ignore"):
            centre = np.mean([_ned3(v.position) for v in truth.vehicles], axis=0)
        where = _enu(centre)
        arrows = []
        v_ned = _designed_velocity_ned(truth, design) if design is not None else None
        if v_ned is not None:
            arrows.append(_arrow(where, np.asarray(_enu(v_ned)), _CYAN, 2.0, size))
        entities.append(
            entity(
                "centroid",
                spheres=[
                    SpherePrimitive(
                        pose=_pose(where),
                        size=Vector3(x=0.5 * size, y=0.5 * size, z=0.5 * size),
                        color=_color(_WHITE),
                    )
                ],
                arrows=[a for a in arrows if a is not None],
            )
        )
        max_err = max((abs(e[3]) for e in errors), default=None)
        counts = " ".join(f"{n} {s}" for s, n in fleet.counts().items()) or "no status yet"
        t_text = "-" if truth.t is None else f"{truth.t:.1f} s"
        err_text = "-" if max_err is None else f"{max_err:.3f} m"
        text = f"phase {fleet.phase}  t {t_text}\nmax |e| {err_text}\n{counts}"
        top = max(float(_ned3(v.position)[0]) for v in truth.vehicles)
        entities.append(
            entity(
                "panel",
                metadata=[
                    KeyValuePair(key="phase", value=fleet.phase),
                    KeyValuePair(
                        key="max_error_m", value="" if max_err is None else f"{max_err:.4f}"
                    ),
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose((where[0], top + 3.0 * size, where[2])),
                        billboard=True,
                        font_size=16.0,
                        scale_invariant=True,
                        color=_color(_WHITE),
                        text=text,
                    )
                ],
            )
        )
    return SceneUpdate(entities=entities)


def poses_in_frame(truth: TruthFrame, *, frame_id: str = FRAME_ID) -> PosesInFrame:
    """A foxglove.PosesInFrame of every vehicle (ENU, ordered by vehicle id)."""
    return PosesInFrame(
        timestamp=_time(truth.stamp_ns),
        frame_id=frame_id,
        poses=[
            _pose(_enu(v.position), _heading_quat(v.yaw))
            for v in sorted(truth.vehicles, key=lambda v: v.id)
        ],
    )


class VizBuilder:
    """Turns what crosses the wire into (key, SDK message) pairs for the viz channels.

    Scenes are drawn from truth frames at most rate_hz, throttled by the truth stamp, so it
    behaves the same live and on a recorded file; rate_hz <= 0 disables them. Statuses, control
    reports and fleet commands only update the FleetView the scene is drawn with.
    """

    def __init__(self, fleet: str, *, rate_hz: float = 10.0, red_at_m: float = 1.0) -> None:
        self.fleet = fleet
        self.design: DesignRecord | None = None
        self.view = FleetView()
        self.red_at_m = red_at_m
        self._period_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
        self._enabled = rate_hz > 0
        self._next_ns: int | None = None

    def set_design(self, design: DesignRecord) -> None:
        self.design = design

    def observe(self, kind: type | None, payload: bytes, recv_ns: int) -> None:
        """Feed a status, control report or fleet command (other kinds are ignored)."""
        name = getattr(kind, "__name__", "")
        if name == "AgentStatus":
            self.view.status(payload, recv_ns)
        elif name == "ControlReport":
            self.view.control(payload, recv_ns)
        elif name == "FleetCommand":
            self.view.command(payload)

    def from_truth(self, truth: TruthFrame, recv_ns: int | None = None) -> list[tuple[str, Any]]:
        if not self._enabled:
            return []
        nxt = self._next_ns
        # A stamp far behind the schedule is a new run (or a replay): start over.
        if nxt is not None and nxt - 2 * self._period_ns <= truth.stamp_ns < nxt:
            return []
        self._next_ns = truth.stamp_ns + self._period_ns
        scene = scene_update(
            truth, self.design, fleet=self.view, now_ns=recv_ns, red_at_m=self.red_at_m
        )
        return [
            (keys.viz_scene(self.fleet), scene),
            (keys.viz_poses(self.fleet), poses_in_frame(truth)),
        ]
