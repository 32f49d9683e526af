"""The monitor's pure core: messages in, a `MonitorSnapshot` of the fleet out.

`build_snapshot` turns the latest statuses, control reports, states and truth into per-agent
and per-edge views and the formation's measured scale and angular velocity (from the truth
when the plant publishes it, else from the agents' own states, in swarm.geo's WGS84 tangent
plane like the agents). No Zenoh, no clock: unit-tested on hand-made messages.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm.clock import NS_PER_S
from swarm.geo import Geodetic, geodetic_to_ned
from swarm.messages import (
    AgentState,
    AgentStatus,
    ControlReport,
    DesignRecord,
    TruthFrame,
)

__all__ = [
    "AgentView",
    "EdgeView",
    "MonitorSnapshot",
    "build_snapshot",
    "angular_velocity",
    "geodetic_to_local_ned",
    "FRESH_S",
]

FRESH_S = 2.0  # a control report or truth frame older than this is not used


@dataclass(frozen=True)
class AgentView:
    agent_id: int
    state: str  # lifecycle state, "lost" (token gone) or "-" (never heard)
    alive: bool
    loop_rate_hz: float | None = None
    data_age_ms: float | None = None
    holding: bool = False
    hold_reason: str = ""
    stale_neighbours: tuple[int, ...] = ()
    status_age_s: float | None = None
    note: str = ""
    dropped: int | None = None  # the agent's dropped messages in all (AgentStatus.dropped)


@dataclass(frozen=True)
class EdgeView:
    edge: int
    tail: int
    head: int
    desired_m: float | None = None
    measured_m: float | None = None
    error_m: float | None = None
    d_star_m: float | None = None


@dataclass(frozen=True)
class MonitorSnapshot:
    fleet: str
    now_ns: int
    scenario: str = ""
    mission_t0_ns: int | None = None
    duration_s: float | None = None
    agents: tuple[AgentView, ...] = ()
    edges: tuple[EdgeView, ...] = ()
    max_abs_error_m: float | None = None
    angular_velocity_rad_s: float | tuple[float, ...] | None = None  # scenario frame
    angular_velocity_source: str = ""  # "truth" | "states" | ""
    design_angular_velocity_rad_s: float | tuple[float, ...] | None = None
    scale: float | None = None  # mean measured / d* (or / desired when d* is unknown)
    scale_desired: float | None = None  # mean desired / d*; None when d* is unknown
    events: tuple[str, ...] = ()
    dropped: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def mission_time_s(self) -> float | None:
        if self.mission_t0_ns is None:
            return None
        return (self.now_ns - self.mission_t0_ns) / NS_PER_S

    def state_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for agent in self.agents:
            counts[agent.state] = counts.get(agent.state, 0) + 1
        return counts


# --- pure formation measurements -------------------------------------------------------------


def geodetic_to_local_ned(
    lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray
) -> np.ndarray:
    """NED (metres, (n, 3)) about the first point, in swarm.geo's WGS84 tangent plane: the
    same Earth model as the plant and the agents."""
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    alt = np.asarray(alt_m, dtype=float)
    return geodetic_to_ned(Geodetic(float(lat[0]), float(lon[0]), float(alt[0])), lat, lon, alt)


def angular_velocity(
    positions_ned_m: np.ndarray, velocities_ned_m_s: np.ndarray, dims: int = 2
) -> float | tuple[float, float, float] | None:
    """Rigid-body angular velocity of a group about its centroid.

    2D (north-east plane): scalar, positive from north toward east (scenario axis 1 toward
    axis 2). 3D: least-squares w in v - v_c = w x r + k r (the k r term absorbs scaling), in
    the frame of the inputs (NED here; build_snapshot turns it into the scenario frame).
    None when the group has fewer than two distinct points.
    """
    p = np.asarray(positions_ned_m, dtype=float)
    v = np.asarray(velocities_ned_m_s, dtype=float)
    if p.ndim != 2 or p.shape[0] < 2:
        return None
    r = p - p.mean(axis=0)
    dv = v - v.mean(axis=0)
    if dims == 2:
        r2, dv2 = r[:, :2], dv[:, :2]
        denom = float(np.sum(r2 * r2))
        if denom <= 1e-9:
            return None
        return float(np.sum(r2[:, 0] * dv2[:, 1] - r2[:, 1] * dv2[:, 0]) / denom)
    rows = []
    rhs = []
    for ri, vi in zip(r, dv, strict=True):
        # w x r = -[r]x w
        rx = np.array([[0.0, ri[2], -ri[1]], [-ri[2], 0.0, ri[0]], [ri[1], -ri[0], 0.0]])
        rows.append(np.hstack([rx, ri[:, None]]))
        rhs.append(vi)
    a = np.vstack(rows)
    if np.linalg.matrix_rank(a) < 4:
        return None
    sol, *_ = np.linalg.lstsq(a, np.concatenate(rhs), rcond=None)
    return (float(sol[0]), float(sol[1]), float(sol[2]))


def _age_s(now_ns: int, stamp_ns: int | None) -> float | None:
    if stamp_ns is None:
        return None
    return max(0.0, (now_ns - stamp_ns) / NS_PER_S)


def build_snapshot(
    *,
    fleet: str,
    now_ns: int,
    statuses: dict[int, tuple[AgentStatus, int]] | None = None,
    controls: dict[int, tuple[ControlReport, int]] | None = None,
    states: dict[int, tuple[AgentState, int]] | None = None,
    truth: TruthFrame | None = None,
    truth_recv_ns: int | None = None,
    alive: Iterable[int] = (),
    expected: Iterable[int] = (),
    record: DesignRecord | None = None,
    scenario: str = "",
    mission_t0_ns: int | None = None,
    duration_s: float | None = None,
    rejoining: Iterable[int] = (),
    events: Sequence[str] = (),
    dropped: int = 0,
) -> MonitorSnapshot:
    """The monitor's view of the fleet from the latest messages (pure)."""
    statuses = statuses or {}
    controls = controls or {}
    states = states or {}
    alive_set = set(alive)
    expected_set = set(expected)
    busy = set(rejoining)
    fresh_controls = {
        aid: rep
        for aid, (rep, recv_ns) in controls.items()
        if (now_ns - recv_ns) / NS_PER_S <= FRESH_S and (aid in alive_set or not alive_set)
    }
    if mission_t0_ns is None:
        t0s = [st.mission_t0_ns for st, _ in statuses.values() if st.mission_t0_ns is not None]
        mission_t0_ns = max(set(t0s), key=t0s.count) if t0s else None

    agents = []
    for aid in sorted(expected_set | alive_set | set(statuses)):
        status = statuses.get(aid, (None, 0))[0]
        report = fresh_controls.get(aid)
        is_alive = aid in alive_set
        if status is None:
            state = "-" if is_alive else "missing"
        else:
            state = status.state if is_alive or not alive_set else "lost"
        notes = []
        if expected_set and aid not in expected_set:
            notes.append("not in scenario")
        if aid in busy:
            notes.append("rejoining")
        if status is not None and status.last_error:
            notes.append(status.last_error)
        if report is not None and report.hold_reason:
            notes.append(report.hold_reason)
        data_age = None
        if report is not None:
            data_age = report.timing.data_age_s * 1e3
        elif status is not None and status.state in ("running", "holding"):
            data_age = status.data_age_s * 1e3
        stale = tuple(report.stale_neighbours if report is not None else
                      (status.stale_neighbours if status is not None else ()))
        agents.append(
            AgentView(
                agent_id=aid,
                state=state,
                alive=is_alive,
                loop_rate_hz=status.loop_rate_hz if status is not None else None,
                data_age_ms=data_age,
                holding=bool(report.holding) if report is not None else state == "holding",
                hold_reason=report.hold_reason if report is not None else "",
                stale_neighbours=stale,
                status_age_s=_age_s(now_ns, status.stamp_ns) if status is not None else None,
                note="; ".join(notes),
                dropped=sum(status.dropped.values()) if status is not None else None,
            )
        )

    d_star = {e.id: (e.tail, e.head, e.distance) for e in record.edges} if record else {}
    seen: dict[int, tuple[int, int, float, float, float, bool]] = {}
    for aid, rep in fresh_controls.items():
        for er in rep.edges:
            tail, head = (aid, er.neighbour) if er.role == "tail" else (er.neighbour, aid)
            is_tail = er.role == "tail"
            prev = seen.get(er.edge)
            if prev is None or (is_tail and not prev[5]):
                seen[er.edge] = (tail, head, er.desired_m, er.measured_m, er.error_m, is_tail)
    edges = []
    for eid in sorted(set(seen) | set(d_star)):
        star = d_star.get(eid)
        got = seen.get(eid)
        tail, head = (got[0], got[1]) if got else (star[0], star[1])
        edges.append(
            EdgeView(
                edge=eid,
                tail=tail,
                head=head,
                desired_m=got[2] if got else None,
                measured_m=got[3] if got else None,
                error_m=got[4] if got else None,
                d_star_m=star[2] if star else None,
            )
        )
    errors = [abs(e.error_m) for e in edges if e.error_m is not None]
    max_abs = max(errors) if errors else None

    scale = scale_desired = None
    with_star = [e for e in edges if e.measured_m is not None and e.d_star_m]
    if with_star:
        scale = float(np.mean([e.measured_m / e.d_star_m for e in with_star]))
        scale_desired = float(np.mean([e.desired_m / e.d_star_m for e in with_star]))
    else:
        ratios = [e.measured_m / e.desired_m for e in edges if e.measured_m and e.desired_m]
        if ratios:
            scale = float(np.mean(ratios))

    dims = record.dims if record is not None else 2
    omega = None
    source = ""
    if truth is not None and truth.vehicles and (
        truth_recv_ns is None or (now_ns - truth_recv_ns) / NS_PER_S <= FRESH_S
    ):
        vehicles = [v for v in truth.vehicles if not expected_set or v.id in expected_set]
        if len(vehicles) >= 2:
            omega = angular_velocity(
                np.array([v.position for v in vehicles]),
                np.array([v.velocity for v in vehicles]),
                dims,
            )
            source = "truth" if omega is not None else ""
    if omega is None:
        fresh_states = [
            st
            for aid, (st, recv_ns) in sorted(states.items())
            if (now_ns - recv_ns) / NS_PER_S <= FRESH_S and (not expected_set or aid in expected_set)
        ]
        if len(fresh_states) >= 2:
            pos = geodetic_to_local_ned(
                np.array([s.lat_deg for s in fresh_states]),
                np.array([s.lon_deg for s in fresh_states]),
                np.array([s.alt_m for s in fresh_states]),
            )
            vel = np.array([s.velocity_ned_m_s for s in fresh_states])
            omega = angular_velocity(pos, vel, dims)
            source = "states" if omega is not None else ""
    if isinstance(omega, tuple):
        # NED -> scenario frame (x north, y east, z up): a reflection, so the pseudo-vector
        # picks up det = -1: (w_n, w_e, w_d) -> (-w_n, -w_e, w_d).
        omega = (-omega[0], -omega[1], omega[2])
    design_w = None
    if record is not None:
        w = record.angular_velocity
        design_w = tuple(float(x) for x in w) if isinstance(w, list) else float(w)
    return MonitorSnapshot(
        fleet=fleet,
        now_ns=now_ns,
        scenario=scenario or (record.scenario if record is not None else ""),
        mission_t0_ns=mission_t0_ns,
        duration_s=duration_s,
        agents=tuple(agents),
        edges=tuple(edges),
        max_abs_error_m=max_abs,
        angular_velocity_rad_s=omega,
        angular_velocity_source=source,
        design_angular_velocity_rad_s=design_w,
        scale=scale,
        scale_desired=scale_desired,
        events=tuple(events[-6:]),
        dropped=dropped,
    )
