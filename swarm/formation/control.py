"""The pure per-tick step of an agent: states -> body-frame relative vectors -> law -> command.

Deterministic, no I/O and no clock: the agent process calls `compute_command` every tick with
the messages it holds, and replay calls it again with the recorded messages (`replay_command`)
to check that the command is reproduced exactly.

Frames and conventions
- Positions travel as geodetic coordinates (AgentState.lat_deg/lon_deg/alt_m). The relative
  vector of edge k = (tail, head) is z_k = p_tail - p_head, taken in NED with
  geo.geodetic_difference_ned (exactly antisymmetric, so both ends measure opposite vectors).
- Each state is first extrapolated to the control instant with its own stamped NED velocity
  (docs/paper-notes.md: at several m/s one 20 ms tick of measurement age costs 0.18 m of
  formation error),
  plus config.hold_lead_s: the law (states, d(t), mu(t)) is evaluated at the middle of the
  zero-order hold the vehicle flies until the next tick (scenario agents.hold_lead = 0.5 of a
  period by default), which takes the hold error from first to second order.
- The vector is then rotated into this agent's body frame by its own heading only (yaw psi):
  x forward, y right, z down. That is MAVLink's MAV_FRAME_BODY_NED for velocities, so the
  law's output goes to the vehicle unchanged. No common frame is ever used by the law.
- 2D scenarios live in the north-east plane (scenario x = north, y = east): the law sees the
  (forward, right) components, and the vertical command is a P loop holding the configured
  altitude (above the vehicle's home, i.e. its local origin).
- 3D scenarios: the law sees all three body axes (forward, right, DOWN). A scenario's z axis is
  up, so a desired shape p* is flown as its mirror image (x, y, -z) in NED; distances are
  unchanged and the same mu produce the mirrored motion, which is the designed motion written
  with z up. Nothing in the agent flips signs: the mirroring is only in where vehicles start.

The command is clipped to config.max_speed_m_s (the law part; the altitude loop has its own
limit), and `clipped` says so. With config.safety the command is then judged by the separation
guard and the geofence (swarm.formation.safety.guard_reason): the agent holds instead, and says
why, when flying it would bring a neighbour closer than the limit, or itself outside the fence,
within the lookahead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from swarm import geo
from swarm.errors import DesignError, ScalingError
from swarm.formation import law, phase_law, scaling
from swarm.messages import (
    AgentConfig,
    AgentState,
    ConfigPhase,
    ControlReport,
    EdgeReport,
    NeighbourInput,
    ScalingConstantRate,
    ScalingRamp,
    ScalingSine,
)

if TYPE_CHECKING:
    import numpy as np

# numpy and swarm.formation.safety (which needs numpy) are imported where they are used, not
# here: an agent's tick runs in plain floats, and an agent process without numpy is ~19 MB
# smaller (issue 14). The commands are tuples of floats for the same reason.

__all__ = [
    "ControlOutput",
    "compute_command",
    "altitude_command_down_m_s",
    "takeoff_command",
    "hold_command",
    "body_from_ned",
    "ned_from_body",
    "relative_ned_m",
    "extrapolated_age_s",
    "check_config",
    "neighbours_of",
    "state_problem",
    "replay_command",
    "COMMANDED_HOLD",
    "FLEET_PAUSE",
    "COASTING",
    "ALTITUDE_GAIN_PER_S",
    "MAX_CLIMB_M_S",
    "VALIDATION_HORIZON_S",
]

COMMANDED_HOLD = "commanded hold"
FLEET_PAUSE = "fleet pause"  # the hold of the fleet-wide pause (swarm.formation.pause)
COASTING = "coasting with the silent vehicles until their failsafe"  # a fleet pause's first part
ALTITUDE_GAIN_PER_S = 1.5  # vertical P gain: m/s of climb per m of altitude error
MAX_CLIMB_M_S = 3.0  # PX4's default MPC_Z_VEL_MAX_UP
VALIDATION_HORIZON_S = 3600.0  # an agent does not know the mission length: one hour covers it


@dataclass(frozen=True)
class ControlOutput:
    """What one tick computed. command_body_m_s is (forward, right, down) in m/s."""

    command_body_m_s: tuple[float, float, float]
    t_s: float  # mission time of the control instant
    edges: list[EdgeReport] = field(default_factory=list)  # at the law's instant, t_s + hold_lead_s
    holding: bool = False
    hold_reason: str = ""
    stale_neighbours: list[int] = field(default_factory=list)
    own_input: NeighbourInput | None = None
    neighbour_inputs: list[NeighbourInput] = field(default_factory=list)
    data_age_s: float = 0.0  # oldest input's age at the control instant (before extrapolation)
    clipped: bool = False
    law_body_m_s: tuple[float, ...] | None = None  # the law's output before clipping (None if holding)
    phase: int = 0  # the mission phase of the tick (phase_law.phase_of; 0 = the base)


def body_from_ned(v_ned: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Rotate NED vectors (..., 2 or 3) into the body frame of heading yaw (yaw only)."""
    import numpy as np

    v = np.asarray(v_ned, dtype=float)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out = v.copy()
    out[..., 0] = c * v[..., 0] + s * v[..., 1]
    out[..., 1] = -s * v[..., 0] + c * v[..., 1]
    return out


def ned_from_body(v_body: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Inverse of body_from_ned."""
    return body_from_ned(v_body, -yaw_rad)


def _geodetic(state: AgentState) -> geo.Geodetic:
    return geo.Geodetic(state.lat_deg, state.lon_deg, state.alt_m)


def extrapolated_age_s(state: AgentState, control_ns: int) -> float:
    return (control_ns - state.stamp_ns) / 1e9


def relative_ned_m(
    tail: AgentState, head: AgentState, control_ns: int, extrapolate: bool = True
) -> np.ndarray:
    """z = p_tail - p_head in NED (3,), both extrapolated to control_ns with their velocities."""
    import numpy as np

    return np.array(_relative_ned(tail, head, control_ns, extrapolate))


def _relative_ned(
    tail: AgentState, head: AgentState, control_ns: int, extrapolate: bool
) -> tuple[float, float, float]:
    # relative_ned_m in plain floats (numpy on 3-vectors costs ~10x more per tick), the same
    # operations in the same order: z + v_tail * age_tail - v_head * age_head.
    z = geo.difference_ned_m(_geodetic(tail), _geodetic(head))
    if not extrapolate:
        return z
    age_t, age_h = extrapolated_age_s(tail, control_ns), extrapolated_age_s(head, control_ns)
    vt, vh = tail.velocity_ned_m_s, head.velocity_ned_m_s
    return (
        z[0] + float(vt[0]) * age_t - float(vh[0]) * age_h,
        z[1] + float(vt[1]) * age_t - float(vh[1]) * age_h,
        z[2] + float(vt[2]) * age_t - float(vh[2]) * age_h,
    )


def _body_from_ned(v: tuple[float, float, float], c: float, s: float, dims: int) -> tuple[float, ...]:
    # body_from_ned of one vector in plain floats (c, s: cos and sin of the yaw), first dims axes.
    body = (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])
    return body[:dims]


def state_problem(state: AgentState) -> str:
    """Why a (typed, decoded) state cannot be used ("" if it can)."""
    if len(state.velocity_ned_m_s) != 3:
        return f"velocity_ned_m_s has {len(state.velocity_ned_m_s)} components"
    if len(state.position_local_ned_m) not in (0, 3):
        return f"position_local_ned_m has {len(state.position_local_ned_m)} components"
    values = [state.lat_deg, state.lon_deg, state.alt_m, state.yaw_rad, *state.velocity_ned_m_s]
    if not all(math.isfinite(v) for v in values) or not all(
        math.isfinite(v) for v in state.position_local_ned_m
    ):
        return "a non-finite number"
    if abs(state.lat_deg) >= 90.0 or abs(state.lon_deg) > 360.0:
        return f"lat/lon ({state.lat_deg}, {state.lon_deg}) out of range"
    return ""


def neighbours_of(config: AgentConfig, phase: ConfigPhase | None = None) -> list[int]:
    """The agent's neighbours in a phase (default the base), in the order of its edges (each once)."""
    out: list[int] = []
    for e in phase_law.phase_edges(config, phase):
        other = e.head if e.tail == config.agent_id else e.tail
        if other not in out:
            out.append(other)
    return out


def altitude_command_down_m_s(config: AgentConfig, own: AgentState, control_ns: int) -> float:
    """Vertical velocity (down positive) of the P loop holding config.altitude_m above home."""
    if len(own.position_local_ned_m) != 3:
        return 0.0
    down_m = own.position_local_ned_m[2]
    if config.extrapolate:
        down_m += own.velocity_ned_m_s[2] * extrapolated_age_s(own, control_ns)
    error_m = down_m - (-config.altitude_m)  # > 0: below the target altitude
    return float(min(max(-ALTITUDE_GAIN_PER_S * error_m, -MAX_CLIMB_M_S), MAX_CLIMB_M_S))


Velocity = tuple[float, float, float]
_ZERO: Velocity = (0.0, 0.0, 0.0)


def takeoff_command(config: AgentConfig, own: AgentState, control_ns: int) -> Velocity:
    """Climb to (and keep) config.altitude_m with zero horizontal velocity."""
    return (0.0, 0.0, altitude_command_down_m_s(config, own, control_ns))


def hold_command(config: AgentConfig, own: AgentState, control_ns: int) -> Velocity:
    """Holding: zero horizontal velocity; 2D keeps the altitude loop, 3D stops in place."""
    if config.dims == 2:
        return takeoff_command(config, own, control_ns)
    return _ZERO


def _coast_command(
    config: AgentConfig, own: AgentState, control_ns: int, coast_body_m_s: Sequence[float]
) -> Velocity:
    """The coast of a fleet pause: the given body velocity; 2D keeps the hold's altitude loop."""
    coast = [float(x) for x in coast_body_m_s]
    if config.dims == 2:
        return (coast[0], coast[1], hold_command(config, own, control_ns)[2])
    return (coast[0], coast[1], coast[2])


def _hold_or_zero(config: AgentConfig, own: AgentState, control_ns: int, own_problem: str) -> Velocity:
    if own_problem:
        return _ZERO  # nothing to hold the altitude with
    return hold_command(config, own, control_ns)


def compute_command(
    config: AgentConfig,
    own: AgentState,
    neighbours: Mapping[int, AgentState],
    control_ns: int,
    t0_ns: int,
    *,
    not_alive: Collection[int] = (),
    hold_reason: str = "",
    coast_body_m_s: Sequence[float] | None = None,
) -> ControlOutput:
    """One control tick.

    own / neighbours: the latest AgentState of this agent and of (at least) its neighbours.
    control_ns: the instant every state is extrapolated to; t0_ns: the mission epoch (t = 0).
    not_alive: neighbours whose liveliness token is gone (they make the agent hold).
    hold_reason: non-empty = hold on command (the text is reported first).
    coast_body_m_s: the fleet pause coasts (swarm.formation.pause): a tick that holds for nothing
    but the fleet pause and stale or lost neighbours flies this velocity (the agent's last command
    of the law; 2D: horizontal, the altitude loop as in a hold) instead of stopping, as the
    silent agents' vehicles fly their last setpoint until their failsafe. Not with a safety
    guard (it could not check the silent neighbours).
    A neighbour that is missing, not alive, whose state is unusable (state_problem) or older
    than config.neighbour_timeout_s makes the agent hold; so does its own state being unusable
    or that old. Never raises on bad data: a degenerate geometry (two agents at one point) or a
    non-finite result holds too, with the reason. So does the safety guard (config.safety):
    "separation: neighbour j ..." or "geofence: ..." (the tick's edges are still reported).
    """
    t_s = (control_ns - t0_ns) / 1e9
    me = config.agent_id
    phase = phase_law.phase_of(config, control_ns - t0_ns)
    share = phase_law.phase_edges(config, phase)
    timeout_s = config.neighbour_timeout_s
    reasons = [hold_reason] if hold_reason else []
    own_age = extrapolated_age_s(own, control_ns)
    ages = [own_age]
    own_problem = state_problem(own)
    if own_problem:
        reasons.append(f"own state unusable: {own_problem}")
    elif own_age > timeout_s:
        reasons.append(f"own state stale ({own_age:.2f} s old, limit {timeout_s:g} s)")
    stale: list[int] = []
    inputs: list[NeighbourInput] = []
    dead = set(not_alive)
    for other in neighbours_of(config, phase):
        state = neighbours.get(other)
        if state is not None:
            inputs.append(NeighbourInput(agent_id=other, seq=state.seq, stamp_ns=state.stamp_ns))
        if other in dead:
            stale.append(other)
            reasons.append(f"neighbour {other} not alive")
        elif state is None:
            stale.append(other)
            reasons.append(f"no state from neighbour {other}")
        elif problem := state_problem(state):
            stale.append(other)
            reasons.append(f"neighbour {other} state unusable: {problem}")
        else:
            age = extrapolated_age_s(state, control_ns)
            if age > timeout_s:
                stale.append(other)
                reasons.append(f"neighbour {other} stale ({age:.2f} s old, limit {timeout_s:g} s)")
            else:
                ages.append(age)
    own_input = NeighbourInput(agent_id=me, seq=own.seq, stamp_ns=own.stamp_ns)
    common = dict(
        t_s=t_s,
        stale_neighbours=stale,
        own_input=own_input,
        neighbour_inputs=inputs,
        data_age_s=max(ages),
        phase=phase.phase if phase is not None else 0,
    )
    if reasons:
        command = _hold_or_zero(config, own, control_ns, own_problem)
        own_stale = bool(own_problem) or own_age > timeout_s
        if coast_body_m_s is not None and hold_reason.startswith(FLEET_PAUSE) and not own_stale and config.safety is None:
            command = _coast_command(config, own, control_ns, coast_body_m_s)
            reasons.append(COASTING)
        return ControlOutput(
            command_body_m_s=command,
            holding=True,
            hold_reason="; ".join(reasons),
            **common,
        )

    # The law's instant: hold_lead_s after the tick (the middle of the zero-order hold the vehicle
    # flies until the next tick, with the scenario's default), every state extrapolated there.
    lead_ns = round(config.hold_lead_s * 1e9) if config.extrapolate else 0
    at_ns = control_ns + lead_ns
    t_law = t_s + lead_ns / 1e9
    dims = config.dims
    c, s = math.cos(own.yaw_rad), math.sin(own.yaw_rad)
    z_body: list[tuple[float, ...]] = []
    role: list[float] = []
    for e in share:
        tail = own if e.tail == me else neighbours[e.tail]
        head = own if e.head == me else neighbours[e.head]
        z_body.append(_body_from_ned(_relative_ned(tail, head, at_ns, config.extrapolate), c, s, dims))
        role.append(law.TAIL if e.tail == me else law.HEAD)
    try:
        d, mu = phase_law.law_terms(config, phase, t_law)
        gain = config.gain if phase is None else phase.gain
        u = law.agent_velocity_floats(z_body, role, d, mu, gain)
        if not all(math.isfinite(x) for x in u):
            raise DesignError(f"non-finite velocity {list(u)}")
    except DesignError as exc:  # phase_law turns a singular morph solve into one too
        return ControlOutput(
            command_body_m_s=hold_command(config, own, control_ns),
            holding=True,
            hold_reason=f"law: {exc}",
            **common,
        )
    measured = [law.norm(z) for z in z_body]
    edges = [
        EdgeReport(
            edge=e.edge,
            neighbour=e.head if e.tail == me else e.tail,
            role="tail" if e.tail == me else "head",
            z_body_m=list(z_body[row]),
            measured_m=measured[row],
            desired_m=float(d[row]),
            error_m=float(measured[row] - d[row]),
            mu=float(mu[row]),
        )
        for row, e in enumerate(share)
    ]
    speed = law.norm(u)
    clipped = speed > config.max_speed_m_s
    u_cmd = [x * (config.max_speed_m_s / speed) for x in u] if clipped else u
    if dims == 2:
        command = (float(u_cmd[0]), float(u_cmd[1]), altitude_command_down_m_s(config, own, at_ns))
    else:
        command = (float(u_cmd[0]), float(u_cmd[1]), float(u_cmd[2]))
    if config.safety is not None and (guard := _guard(config, own, neighbours, control_ns, phase, command)):
        return ControlOutput(
            command_body_m_s=hold_command(config, own, control_ns),
            edges=edges,
            holding=True,
            hold_reason=guard,
            **common,
        )
    return ControlOutput(
        command_body_m_s=command,
        edges=edges,
        clipped=clipped,
        law_body_m_s=tuple(float(x) for x in u),
        **common,
    )


def _guard(
    config: AgentConfig,
    own: AgentState,
    neighbours: Mapping[int, AgentState],
    control_ns: int,
    phase: ConfigPhase | None,
    command_body_m_s: Velocity,
) -> str:
    """The separation guard and the geofence (swarm.formation.safety) at the control instant,
    for the command about to be flown: why to hold, or ""."""
    import numpy as np

    from swarm.formation import safety

    command_ned = ned_from_body(command_body_m_s, own.yaw_rad)
    relative = []
    for other in neighbours_of(config, phase):
        state = neighbours[other]
        z = relative_ned_m(own, state, control_ns, config.extrapolate)
        relative.append((other, z, np.asarray(state.velocity_ned_m_s, dtype=float)))
    local = list(own.position_local_ned_m)
    if len(local) == 3 and config.extrapolate:
        age_s = extrapolated_age_s(own, control_ns)
        local = [p + v * age_s for p, v in zip(local, own.velocity_ned_m_s, strict=True)]
    return safety.guard_reason(config.safety, relative, local, command_ned)


def _finite(value: float) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def check_config(config: AgentConfig, *, fleet: str, agent_id: int) -> str:
    """Why this agent must refuse the configuration ("" if it is acceptable).

    Beyond the typed decode (which already checked types, d* > 0, gain > 0, rate): the fleet and
    agent, edges incident to this agent and not degenerate, unique edge ids and neighbour pairs,
    finite numbers, and a scaling signal with 1 + s(t) > 0 over VALIDATION_HORIZON_S.
    """
    if config.fleet != fleet:
        return f"configuration for fleet {config.fleet!r} sent to fleet {fleet!r}"
    if config.agent_id != agent_id:
        return f"configuration for agent {config.agent_id} sent to agent {agent_id}"
    if config.dims not in (2, 3):
        return f"dims = {config.dims}: must be 2 or 3"
    if not config.edges:
        return f"agent {agent_id} has no edges"
    for name in ("gain", "rate_hz", "neighbour_timeout_s", "altitude_m", "max_speed_m_s"):
        value = getattr(config, name)
        if not _finite(value):
            return f"{name} = {value} is not a finite number"
    if config.dims == 2 and config.altitude_m <= 0:
        return f"altitude_m = {config.altitude_m}: a 2D formation flies above its home (> 0 m)"
    seen_ids: set[int] = set()
    pairs: dict[frozenset[int], int] = {}
    for e in config.edges:
        label = f"edge {e.edge} ({e.tail}->{e.head})"
        if agent_id not in (e.tail, e.head):
            return f"{label} is not incident to agent {agent_id}"
        if e.tail == e.head:
            return f"{label} joins agent {e.tail} to itself"
        if e.edge < 1:
            return f"{label}: edge ids start at 1"
        if e.edge in seen_ids:
            return f"edge id {e.edge} appears twice"
        seen_ids.add(e.edge)
        pair = frozenset((e.tail, e.head))
        if pair in pairs:
            return f"edges {pairs[pair]} and {e.edge} both join agents {e.tail} and {e.head}"
        pairs[pair] = e.edge
        if not _finite(e.d_star_m) or e.d_star_m <= 0:
            return f"{label}: d_star_m = {e.d_star_m} must be a finite distance > 0"
        for part in ("translation", "rotation", "scaling"):
            value = getattr(e.mu, part)
            if not _finite(value):
                return f"{label}: mu.{part} = {value} is not a finite number"
    spec = config.scaling
    if isinstance(spec, ScalingConstantRate | ScalingSine | ScalingRamp):
        try:
            scaling.validate(spec, VALIDATION_HORIZON_S)
        except ScalingError as exc:
            return f"scaling: {exc}"
    if config.safety is not None:
        from swarm.formation import safety

        if problem := safety.share_problem(config.safety):
            return f"safety: {problem}"
    return phase_law.check_phases(config)


def replay_command(
    config: AgentConfig,
    report: ControlReport,
    find_state: Callable[[NeighbourInput], AgentState | None],
    t0_ns: int,
) -> ControlOutput:
    """Recompute a recorded tick from the recorded states it names (for replay --verify).

    find_state returns the AgentState with that agent_id, seq and stamp_ns (None if it was not
    recorded; the tick then holds, as it did live if that neighbour was missing). t0_ns: the
    tick's mission epoch (ControlReport.mission_t0_ns when recorded: t0 plus the fleet pauses).
    """
    own = find_state(report.own_state)
    if own is None:
        raise DesignError(
            f"agent {report.agent_id} tick {report.seq}: own state seq {report.own_state.seq} not recorded"
        )
    states: dict[int, AgentState] = {}
    for ref in report.neighbours:
        state = find_state(ref)
        if state is not None:
            states[ref.agent_id] = state
    commanded = report.hold_reason.split("; ")[0]
    return compute_command(
        config,
        own,
        states,
        report.stamp_ns,
        t0_ns,
        not_alive=report.stale_neighbours,
        hold_reason=commanded if commanded.startswith((COMMANDED_HOLD, FLEET_PAUSE)) else "",
        coast_body_m_s=report.coast_body_m_s,
    )
