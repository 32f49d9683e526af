"""Every message that crosses the wire, as msgspec Structs, JSON encoded.

Typed decode is the validation: `decode(payload, AgentConfig)` either returns a fully typed
value or raises WireError naming the field. Every message carries `v`, the schema version.
Units and frames are in the field names (`_m`, `_m_s`, `_rad`, `_ns`, `_ned`, `_body`); the
truth frame keeps the exact key names of the contract in docs/design.md.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal, TypeVar, get_args

import msgspec

from swarm.errors import WireError

__all__ = [
    "SCHEMA_VERSION",
    "ScalingNone",
    "ScalingConstantRate",
    "ScalingSine",
    "ScalingRamp",
    "ScalingSpec",
    "MuComponents",
    "AgentState",
    "EdgeReport",
    "LoopTiming",
    "NeighbourInput",
    "ControlReport",
    "AgentStatus",
    "PauseWish",
    "ConfigEdge",
    "PhaseEdge",
    "ConfigPhase",
    "ConfigSafety",
    "AgentConfig",
    "ConfigAck",
    "FleetCommand",
    "CommandAck",
    "DesignEdge",
    "DesignRecord",
    "TruthVehicle",
    "TruthFrame",
    "ClockSample",
    "LockstepGate",
    "LockstepGateReply",
    "FleetEvent",
    "MESSAGE_TYPES",
    "LIFECYCLE_STATES",
    "encode",
    "decode",
    "json_schema",
]

SCHEMA_VERSION = 1

_T = TypeVar("_T")

Finite = Annotated[float, msgspec.Meta(description="finite float")]
Vec = list[float]
AgentId = Annotated[int, msgspec.Meta(ge=1)]
# Wall-clock nanoseconds: int64 range, never negative (an unbounded stamp could pin a cache).
StampNs = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Lat = Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)]
Lon = Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)]


class _Msg(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Base: strict decode (unknown keys are errors), keyword-only construction."""


# --- scaling signals: d_k(t) = (1 + s(t)) d_k* ------------------------------------------------


class ScalingNone(_Msg, kw_only=True, tag="none", tag_field="kind"):
    """s(t) = 0."""


class ScalingConstantRate(_Msg, kw_only=True, tag="constant_rate", tag_field="kind"):
    """s(t) = rate * t (1/s)."""

    rate: float


class ScalingSine(_Msg, kw_only=True, tag="sine", tag_field="kind"):
    """s(t) = amplitude * sin(omega t); omega in rad/s."""

    amplitude: float
    omega: float


class ScalingRamp(_Msg, kw_only=True, tag="ramp", tag_field="kind"):
    """Smooth (C^1, smoothstep) transition of the scale 1+s from `from` to `to` over a window.

    s(t) = from - 1 before start_s, to - 1 after start_s + duration_s. s(0) should be 0, so
    `from` is normally 1.0.
    """

    scale_from: float = msgspec.field(name="from", default=1.0)
    scale_to: float = msgspec.field(name="to")
    start_s: float = 0.0
    duration_s: float


ScalingSpec = ScalingNone | ScalingConstantRate | ScalingSine | ScalingRamp


class MuComponents(_Msg, kw_only=True):
    """One motion parameter split by component; `scaling` is per unit ds/dt."""

    translation: float = 0.0
    rotation: float = 0.0
    scaling: float = 0.0


# --- agent -> fleet ------------------------------------------------------------------------------


class AgentState(_Msg, kw_only=True):
    """Stamped navigation state of one agent, as its vehicle reported it.

    Position is geodetic (the common reference a real fleet has through GNSS); velocity is NED.
    `stamp_ns` is the measurement instant on the wall clock; receivers extrapolate with
    velocity_ned_m_s to their control instant.
    """

    v: int = SCHEMA_VERSION
    agent_id: AgentId
    seq: int
    stamp_ns: StampNs
    lat_deg: Lat
    lon_deg: Lon
    alt_m: float
    velocity_ned_m_s: Vec
    yaw_rad: float
    position_local_ned_m: Vec = []
    frame: Literal["geodetic"] = "geodetic"


class EdgeReport(_Msg, kw_only=True):
    """One incident edge as the agent saw it at a control tick."""

    edge: int  # edge id k, 1-based, in the order of the scenario's edge list
    neighbour: int
    role: Literal["tail", "head"]
    z_body_m: Vec  # z_k = p_tail - p_head in this agent's body frame
    measured_m: float
    desired_m: float
    error_m: float
    mu: float  # the total parameter used (translation + rotation*f + scaling*s')


class LoopTiming(_Msg, kw_only=True):
    period_s: float  # since the previous tick
    jitter_s: float  # period - nominal
    compute_s: float  # measurement to command
    data_age_s: float  # oldest input age at the control instant (before extrapolation)
    deadline_missed: bool = False


class NeighbourInput(_Msg, kw_only=True):
    """Which state the agent used for a neighbour (for --verify)."""

    agent_id: int
    seq: int
    stamp_ns: StampNs


class ControlReport(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    agent_id: AgentId
    seq: int
    stamp_ns: StampNs  # the control instant all inputs were extrapolated to
    t_s: float | None  # mission time (since t0), None before start
    config_id: int
    own_state: NeighbourInput
    neighbours: list[NeighbourInput] = []
    edges: list[EdgeReport] = []
    command_body_m_s: Vec
    holding: bool = False
    hold_reason: str = ""
    stale_neighbours: list[int] = []
    timing: LoopTiming
    command_clipped: bool = False  # the law's output exceeded config.max_speed_m_s and was scaled down
    phase: int = 0  # the mission phase this tick flew (0: the base configuration, ConfigPhase.phase)
    # The tick's mission epoch: stamp_ns - t_s, i.e. t0 plus the fleet pauses so far (None: t0).
    mission_t0_ns: StampNs | None = None
    # Coasting in a fleet pause (swarm.formation.pause): the velocity flown instead of the hold,
    # this agent's last command of the law before the pause (None: not coasting).
    coast_body_m_s: Vec | None = None


class PauseWish(_Msg, kw_only=True):
    """One agent's part of the fleet-wide pause (swarm/<fleet>/agent/<id>/pause).

    wishing: this agent holds for a stale or lost neighbour or a ground hold (cause says which),
    since since_ns, when its mission clock read mission_ns; clear_ns: when its last wish ended.
    anchor_*: its mission clock, mission(t) = anchor_mission_ns + (t - anchor_ns) while the fleet
    is not paused (anchor_ns = t0 until the first resume, then the resume instant); paused: it
    holds for the fleet pause now (then it publishes every tick). t0_ns: the mission it is in.
    """

    v: int = SCHEMA_VERSION
    agent_id: AgentId
    seq: int
    stamp_ns: StampNs
    t0_ns: StampNs
    wishing: bool = False
    cause: str = ""
    since_ns: StampNs = 0
    mission_ns: int = 0
    clear_ns: StampNs | None = None
    anchor_mission_ns: int = 0
    anchor_ns: StampNs = 0
    paused: bool = False
    resume_at_ns: StampNs | None = None
    frozen_ns: int | None = None  # paused: the mission time this agent's clock stands at
    # A wish for silent neighbours: until when their vehicles fly their last setpoint (the fleet
    # coasts with them until then, then holds); None: no coast.
    coast_until_ns: StampNs | None = None
    # How long this agent's vehicle flies its last setpoint once the agent falls silent (PX4
    # COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT): its neighbours' coast when it does.
    setpoint_loss_ns: int | None = None



LifecycleState = Literal[
    "starting",
    "connecting",
    "waiting_config",
    "configured",
    "arming",
    "taking_off",
    "ready",
    "running",
    "holding",
    "stopped",
    "landing",
    "landed",
    "error",
]
LIFECYCLE_STATES: tuple[str, ...] = get_args(LifecycleState)


class AgentStatus(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    agent_id: AgentId
    stamp_ns: StampNs
    state: LifecycleState
    last_error: str = ""
    config_id: int | None = None
    mission_t0_ns: StampNs | None = None
    stale_neighbours: list[int] = []
    loop_rate_hz: float = 0.0
    data_age_s: float = 0.0
    dropped: dict[str, int] = {}  # malformed messages counted and dropped, by kind
    deadline_misses: int = 0  # control ticks started more than half a period late (or skipped)
    commanded_hold: bool = False  # holding on a fleet command (not for a stale neighbour)


# --- ground station -> agent ---------------------------------------------------------------


class ConfigEdge(_Msg, kw_only=True):
    """One of the agent's incident edges and the agent's own share of its parameters."""

    edge: int  # edge id k, 1-based, in the order of the scenario's edge list
    tail: AgentId
    head: AgentId
    d_star_m: Annotated[float, msgspec.Meta(gt=0)]
    mu: MuComponents  # this agent's own value: mu_k if it is the tail, mu_tilde_k if the head


class PhaseEdge(_Msg, kw_only=True):
    """One of the agent's incident edges in a phase; z_*: the morph's ends, formation frame."""

    edge: int
    tail: AgentId
    head: AgentId
    d_star_m: Annotated[float, msgspec.Meta(gt=0)]  # after the morph (scale 1)
    mu: MuComponents  # this agent's share of the phase's design (at d_star_m)
    z_from_m: Vec = []  # morph: z_k = p_tail - p_head of the shape at the switch (scaled), m
    z_to_m: Vec = []  # morph: z_k of the phase's shape, m


class ConfigPhase(_Msg, kw_only=True):
    """A mission phase as one agent flies it (swarm/formation/phases.py): from t0 + at_s on the
    mission grid; scale S(t) = scale_base * (1 + s(t - scaling_origin_s)); during a morph
    (morph_s > 0) the shape moves from z_from to z_to and the agent solves its own share of the
    morph's feed-forward from r_from/r_to (its offset from the centroid), velocity and angular
    velocity."""

    phase: Annotated[int, msgspec.Meta(ge=1)]
    at_s: Annotated[float, msgspec.Meta(ge=0)]
    morph_s: Annotated[float, msgspec.Meta(ge=0)] = 0.0
    edges: list[PhaseEdge]
    gain: Annotated[float, msgspec.Meta(gt=0)]
    scaling: ScalingSpec = msgspec.field(default_factory=ScalingNone)
    scaling_origin_s: float = 0.0
    scale_base: Annotated[float, msgspec.Meta(gt=0)] = 1.0
    velocity: Vec = []  # the phase's centroid velocity (formation frame), m/s
    angular_velocity: float | Vec = 0.0  # rad/s: 2D scalar, 3D [wx, wy, wz]
    r_from_m: Vec = []  # morph: this agent's offset from the centroid at the switch, m
    r_to_m: Vec = []  # morph: ... in the phase's shape, m


class ConfigSafety(_Msg, kw_only=True):
    """One agent's separation guard and geofence (swarm/formation/safety.py), in what the agent
    measures itself: its neighbours' relative positions, and its own position and altitude
    relative to its home (LOCAL_POSITION_NED). Every default means "no limit"."""

    min_separation_m: Annotated[float, msgspec.Meta(ge=0)] = 0.0  # 0: no separation guard
    lookahead_s: Annotated[float, msgspec.Meta(ge=0, le=10)] = 0.0  # hold on what this ahead breaks
    floor_m: float | None = None  # altitude above home, m
    ceiling_m: float | None = None
    north_m: list[float] = []  # [min, max] of the local north (from home), m; [] = none
    east_m: list[float] = []
    centre_ned_m: list[float] = []  # [north, east] from home, with radius_m; [] = none
    radius_m: Annotated[float, msgspec.Meta(gt=0)] | None = None


class AgentConfig(_Msg, kw_only=True):
    """What the ground station uploads to one agent: only its own share."""

    v: int = SCHEMA_VERSION
    fleet: str
    agent_id: AgentId
    config_id: int
    dims: Literal[2, 3]
    edges: list[ConfigEdge]
    gain: Annotated[float, msgspec.Meta(gt=0)]
    scaling: ScalingSpec = msgspec.field(default_factory=ScalingNone)
    scale_compensated_rotation: bool = False
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 50.0
    neighbour_timeout_s: Annotated[float, msgspec.Meta(gt=0)] = 0.5
    altitude_m: float = 10.0  # 2D: flight altitude above home, m
    extrapolate: bool = True
    # The law is evaluated this long after the control instant (every state extrapolated there,
    # and d(t), mu(t) taken there): half a period centres the zero-order hold the vehicle flies.
    hold_lead_s: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.0
    max_speed_m_s: Annotated[float, msgspec.Meta(gt=0)] = 20.0
    phases: list[ConfigPhase] = []  # later phases of the mission, by at_s (none: one phase)
    safety: ConfigSafety | None = None  # none: no separation guard, no geofence
    # A lost neighbour (liveliness gone) pauses the whole fleet (scenario [recovery] "pause", the
    # default); False with "reform": only its neighbours hold until the ground station re-forms
    # the survivors (a paused mission clock would never reach the re-formation's switch).
    pause_for_lost: bool = True


class ConfigAck(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    agent_id: int
    config_id: int | None
    ok: bool
    reason: str = ""


CommandKind = Literal["takeoff", "start", "hold", "resume", "stop", "land"]


class FleetCommand(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    cmd_id: str
    kind: CommandKind
    issued_ns: StampNs
    t0_ns: StampNs | None = None  # start: the common mission epoch
    targets: list[int] | None = None  # None = every agent
    # Lockstep schedule: acked at once, applied on the first control tick at or after this
    # (sim) instant; None = at once.
    at_ns: StampNs | None = None


class CommandAck(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    cmd_id: str
    agent_id: int
    kind: CommandKind
    ok: bool
    reason: str = ""
    stamp_ns: StampNs = 0


class DesignEdge(_Msg, kw_only=True):
    id: int  # edge id k, 1-based
    tail: int
    head: int
    distance: float
    mu: MuComponents
    mu_tilde: MuComponents


class DesignRecord(_Msg, kw_only=True):
    v: int = SCHEMA_VERSION
    fleet: str
    scenario: str
    stamp_ns: StampNs
    dims: Literal[2, 3]
    positions: list[Vec]
    gain: float
    velocity: Vec
    angular_velocity: float | Vec
    scaling: ScalingSpec
    scale_compensated_rotation: bool = False
    edges: list[DesignEdge]
    rigidity: dict[str, Any] = {}
    scenario_toml: str = ""
    config_id: int | None = None  # the agents' configuration of this design (a phase upload's)


# --- plant ------------------------------------------------------------------------------------


class TruthVehicle(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    id: int
    position: Vec  # world NED, m
    velocity: Vec  # world NED, m/s
    yaw: float  # rad


class TruthFrame(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The contract of docs/design.md (plus `v`)."""

    stamp_ns: StampNs
    t: float | None
    vehicles: list[TruthVehicle]
    v: int = SCHEMA_VERSION


class ClockSample(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A lockstep plant's simulated time (swarm/<fleet>/clock), for processes without MAVLink.

    stamp_ns: the sim instant (ns from the Unix epoch; sim time starts at swarm.clock.SIM_EPOCH_NS);
    step: control periods since the epoch; period_ns: the lockstep period; speed: the pacing
    (None = as fast as possible); members: vehicle ids in the barrier; dropped: ids dropped after
    the wall-clock timeout and not back.
    """

    stamp_ns: StampNs
    step: int
    period_ns: int
    speed: float | None = None
    members: list[int] = []
    dropped: list[int] = []
    gate_ns: StampNs | None = None  # the plant holds sim time here until the launcher releases it
    v: int = SCHEMA_VERSION


class LockstepGate(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """A request to a lockstep plant's gate queryable (swarm/<fleet>/plant/gate), from
    `swarm run` with [[faults]]. op "arm": hold sim time at each instant of at_ns (after every
    member's setpoint for it is in) until released; sim time does not start before the plant
    is armed when it runs with --lockstep-gated. op "release": go on from the gate at gate_ns,
    vehicles `leave` out of the barrier at once, vehicles `join` expected in it from this
    instant, vehicles `mute` get no step telemetry until a release joins them (a stopped agent
    then wakes to the current instant, not to a backlog of missed ones), vehicles `isolate`
    stay members although their agents' liveliness is gone (an isolate fault: the agent still
    ticks, cut off from Zenoh) until a release names them in `rejoin`."""

    op: Literal["arm", "release"]
    at_ns: list[StampNs] = []
    gate_ns: StampNs | None = None
    leave: list[int] = []
    join: list[int] = []
    mute: list[int] = []
    isolate: list[int] = []
    rejoin: list[int] = []
    v: int = SCHEMA_VERSION


class LockstepGateReply(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    ok: bool
    sim_ns: StampNs  # the plant's current sim instant
    reason: str = ""
    v: int = SCHEMA_VERSION


EventKind = Literal["fault", "exit", "respawn", "recovered", "lost", "back", "reform"]


class FleetEvent(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """Something that happened to the fleet's processes (swarm/<fleet>/events, from `swarm run`):
    a scenario fault applied (kind "fault", action kill|stop|cont|restart|isolate|rejoin), a process that exited
    on its own or was killed (kind "exit", with its exit code), an agent process started again
    (kind "respawn": --respawn or a restart fault) and back in the mission ("recovered").
    From the ground station (source "ground", [recovery] on_agent_lost = "reform"): an agent
    judged lost (kind "lost": its liveliness gone for lost_after_s), one seen back in the mission
    ("back"), and each switch of the fleet to a new framework (kind "reform", action "switch":
    acked by every member, `agents` fly `edges` from mission time `switch_s`, `added_edges` not
    in the scenario; action "refused": nothing changed, detail says why).

    stamp_ns: when, on the run's clock (sim time in lockstep: the exact gate instant); t_s:
    mission time (since t0), None before the start."""

    stamp_ns: StampNs
    t_s: float | None
    kind: EventKind
    process: str  # "agent2", "plant", ...
    agent: int | None = None
    action: str = ""
    exit_code: int | None = None
    detail: str = ""
    source: str = "launcher"
    switch_s: float | None = None  # reform: the mission time of the common switch
    agents: list[int] = []  # reform: the members of the new framework
    edges: list[list[int]] = []  # reform: its (tail, head) edges, 1-based
    added_edges: list[list[int]] = []  # reform: those not in the scenario's framework
    config_id: int | None = None  # reform: the members' new configuration
    v: int = SCHEMA_VERSION


MESSAGE_TYPES: dict[str, type] = {
    "AgentState": AgentState,
    "ControlReport": ControlReport,
    "AgentStatus": AgentStatus,
    "PauseWish": PauseWish,
    "AgentConfig": AgentConfig,
    "ConfigAck": ConfigAck,
    "FleetCommand": FleetCommand,
    "CommandAck": CommandAck,
    "DesignRecord": DesignRecord,
    "TruthFrame": TruthFrame,
    "ClockSample": ClockSample,
    "FleetEvent": FleetEvent,
    "LockstepGate": LockstepGate,
    "LockstepGateReply": LockstepGateReply,
}

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def encode(msg: msgspec.Struct) -> bytes:
    """JSON bytes of a message. Non-finite floats are refused (JSON has no NaN)."""
    data = _encoder.encode(msg)
    # msgspec encodes nan/inf as null; a null where a float belongs would decode as an error on
    # the other side, so refuse at the source with the offending message named. Most nulls are
    # None fields (every ControlReport has some): msgpack writes each float as 0xcb and 8 bytes
    # big-endian, a non-finite one 0xcb 0x7f|0xff 0xf?, so without that pattern there is none,
    # for a microsecond instead of the ~20 us of the walk (issue 14: one report per tick).
    if (
        b"null" in data
        and _may_be_nonfinite(msg)
        and _has_nonfinite(msgspec.to_builtins(msg))
    ):
        raise WireError(f"{type(msg).__name__} contains a non-finite number")
    return data


_msgpack = msgspec.msgpack.Encoder()
_NONFINITE_MSGPACK = re.compile(rb"\xcb[\x7f\xff][\xf0-\xff]")


def _may_be_nonfinite(msg: msgspec.Struct) -> bool:
    try:
        return _NONFINITE_MSGPACK.search(_msgpack.encode(msg)) is not None
    except (OverflowError, TypeError, ValueError):  # what msgpack cannot write (ints over 64 bits)
        return True


def _has_nonfinite(obj: Any) -> bool:
    if isinstance(obj, float):
        return not math.isfinite(obj)
    if isinstance(obj, dict):
        return any(_has_nonfinite(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return any(_has_nonfinite(v) for v in obj)
    return False


def decode(payload: bytes | bytearray | memoryview | str, kind: type[_T]) -> _T:
    """Typed decode; raises WireError naming the type and the offending field."""
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.json.Decoder(kind)
    try:
        msg = dec.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise WireError(f"bad {kind.__name__}: {exc}") from None
    except RecursionError:  # nesting beyond the interpreter's limit inside an Any field
        raise WireError(f"bad {kind.__name__}: JSON nested too deeply") from None
    version = getattr(msg, "v", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise WireError(f"bad {kind.__name__}: schema version {version}, expected {SCHEMA_VERSION}")
    return msg


def json_schema(kind: type) -> dict[str, Any]:
    """JSON schema of a message type (for MCAP channels, encoding 'jsonschema')."""
    return msgspec.json.schema(kind)
