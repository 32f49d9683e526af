"""Live monitor: a pure snapshot of the fleet, rendered as a full-screen table or plain lines.

`build_snapshot` (messages in, `MonitorSnapshot` out) and `render_screen` / `summary_line`
(snapshot in, text out) are pure functions, unit-tested without Zenoh. `Monitor` is the thin
loop around them: it polls the caches, runs the rejoiner, re-publishes the design, and writes
a frame. On a TTY the frame is redrawn in place with ANSI escapes (no curses); otherwise one
summary line per second goes out (CI, logs), plus one line per event.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from ground_station.results import format_table
from swarm.clock import NS_PER_S
from swarm.messages import (
    AgentState,
    AgentStatus,
    ControlReport,
    DesignRecord,
    TruthFrame,
)
from swarm.net import keys, transport

__all__ = [
    "AgentView",
    "EdgeView",
    "MonitorSnapshot",
    "build_snapshot",
    "render_screen",
    "summary_line",
    "progress_bar",
    "angular_velocity",
    "geodetic_to_local_ned",
    "Screen",
    "Monitor",
    "CLEAR_SCREEN",
    "HOME",
]

CLEAR_SCREEN = "\x1b[2J"
HOME = "\x1b[H"
_CLEAR_EOL = "\x1b[K"
_CLEAR_BELOW = "\x1b[J"
_HIDE_CURSOR = "\x1b[?25l"
_SHOW_CURSOR = "\x1b[?25h"

FRESH_S = 2.0  # a control report or truth frame older than this is not used
_EARTH_RADIUS_M = 6_371_000.0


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
    """Flat-earth NED about the first point; display only (metres, good over a few km)."""
    lat = np.radians(np.asarray(lat_deg, dtype=float))
    lon = np.radians(np.asarray(lon_deg, dtype=float))
    alt = np.asarray(alt_m, dtype=float)
    north = (lat - lat[0]) * _EARTH_RADIUS_M
    east = (lon - lon[0]) * _EARTH_RADIUS_M * math.cos(lat[0])
    down = -(alt - alt[0])
    return np.stack([north, east, down], axis=1)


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


# --- rendering -------------------------------------------------------------------------------


def progress_bar(t_s: float, duration_s: float, width: int = 30) -> str:
    """`[#########.........]  30%  14.0 s left` (clipped to [0, duration])."""
    frac = 0.0 if duration_s <= 0 else min(1.0, max(0.0, t_s / duration_s))
    filled = int(round(frac * width))
    left = max(0.0, duration_s - max(0.0, t_s))
    return f"[{'#' * filled}{'.' * (width - filled)}] {frac * 100:3.0f}%  {left:.1f} s left"


def _fmt_w(w: float | tuple[float, ...] | None) -> str:
    if w is None:
        return "-"
    if isinstance(w, tuple):
        return "[" + ", ".join(f"{x:+.3f}" for x in w) + "]"
    return f"{w:+.3f}"


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _time_line(snap: MonitorSnapshot) -> str:
    t = snap.mission_time_s
    if t is None:
        return "mission not started"
    if t < 0:
        return f"mission starts in {-t:.1f} s"
    if snap.duration_s:
        return f"t = {t:6.1f} s  {progress_bar(t, snap.duration_s)}"
    return f"t = {t:6.1f} s"


def _formation_line(snap: MonitorSnapshot) -> str:
    parts = [f"max |e| {_fmt(snap.max_abs_error_m, '.3f')} m"]
    w = f"w {_fmt_w(snap.angular_velocity_rad_s)} rad/s"
    if snap.angular_velocity_source:
        w += f" ({snap.angular_velocity_source})"
    if snap.design_angular_velocity_rad_s is not None:
        w += f" design {_fmt_w(snap.design_angular_velocity_rad_s)}"
    parts.append(w)
    if snap.scale_desired is not None:
        parts.append(f"scale {_fmt(snap.scale, '.3f')} desired {snap.scale_desired:.3f}")
    elif snap.scale is not None:
        parts.append(f"scale/desired {snap.scale:.3f}")
    return "  ".join(parts)


def render_screen(snap: MonitorSnapshot, width: int = 100) -> list[str]:
    """The full-screen frame (one string per line, no escapes)."""
    title = f"swarm-ground monitor  fleet {snap.fleet}"
    if snap.scenario:
        title += f"  scenario {snap.scenario}"
    lines = [title[:width], _time_line(snap)[:width], ""]
    if snap.agents:
        rows = []
        for a in snap.agents:
            rows.append(
                (
                    a.agent_id,
                    a.state,
                    _fmt(a.loop_rate_hz, ".1f"),
                    _fmt(a.data_age_ms, ".1f"),
                    "yes" if a.holding else "-",
                    ",".join(str(n) for n in a.stale_neighbours) or "-",
                    _fmt(a.status_age_s, ".1f"),
                    a.note,
                )
            )
        lines += format_table(
            ("agent", "state", "loop Hz", "data age ms", "holding", "stale", "status age s", "note"),
            rows,
        )
    else:
        lines.append("no agents in the fleet yet")
    if snap.edges:
        lines.append("")
        lines += format_table(
            ("edge", "tail->head", "desired m", "measured m", "error m"),
            (
                (
                    e.edge,
                    f"{e.tail}->{e.head}",
                    _fmt(e.desired_m, ".3f"),
                    _fmt(e.measured_m, ".3f"),
                    _fmt(e.error_m, "+.4f"),
                )
                for e in snap.edges
            ),
        )
    lines += ["", "formation: " + _formation_line(snap)]
    if snap.dropped:
        lines.append(f"malformed messages dropped: {snap.dropped}")
    if snap.events:
        lines += ["", "events:"] + [f"  {ev}" for ev in snap.events]
    return [line[:width] for line in lines]


def summary_line(snap: MonitorSnapshot) -> str:
    """One line per second for logs: time, states, formation, each agent's dropped messages."""
    t = snap.mission_time_s
    if t is None:
        when = "t -"
    elif snap.duration_s and t >= 0:
        left = max(0.0, snap.duration_s - t)
        when = f"t {t:.1f}/{snap.duration_s:g} s ({left:.1f} s left)"
    else:
        when = f"t {t:.1f} s"
    counts = snap.state_counts()
    states = ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no agents"
    line = f"{when} | agents: {states} | {_formation_line(snap)}"
    if snap.agents:
        line += " | dropped " + " ".join(f"{a.agent_id}:{_fmt(a.dropped, 'd')}" for a in snap.agents)
    return line


# --- I/O -------------------------------------------------------------------------------------


class Screen:
    """Writes frames: redrawn in place on a TTY, plain summary lines otherwise."""

    def __init__(self, stream: IO[str] | None = None, tty: bool | None = None) -> None:
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty() if tty is None else tty
        self._started = False
        self._events_seen = 0

    def frame(self, snap: MonitorSnapshot, width: int | None = None) -> None:
        if width is None:
            try:
                import shutil

                width = shutil.get_terminal_size((100, 40)).columns
            except OSError:
                width = 100
        lines = render_screen(snap, width=max(40, width))
        out = [] if self._started else [_HIDE_CURSOR, CLEAR_SCREEN]
        self._started = True
        out.append(HOME)
        out.append("".join(line + _CLEAR_EOL + "\n" for line in lines))
        out.append(_CLEAR_BELOW)
        self.stream.write("".join(out))
        self.stream.flush()

    def line(self, snap: MonitorSnapshot) -> None:
        self.stream.write(summary_line(snap) + "\n")
        self.stream.flush()

    def event(self, text: str) -> None:
        if not self.tty:
            self.stream.write(f"event: {text}\n")
            self.stream.flush()

    def message(self, text: str) -> None:
        """A log line that must survive the screen (printed below the frame on a TTY)."""
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self._started:
            self.stream.write(_SHOW_CURSOR)
            self.stream.flush()


class Monitor:
    """The live loop: poll, rejoin, re-publish the design, draw. Blocks until `until_ns`.

    Refreshes at 4 Hz on a TTY; one summary line per second otherwise.
    """

    def __init__(
        self,
        station: Any,
        *,
        expected: Iterable[int] = (),
        record: DesignRecord | None = None,
        scenario: str = "",
        duration_s: float | None = None,
        t0_ns: int | None = None,
        rejoiner: Any = None,
        screen: Screen | None = None,
        design_period_s: float = 3.0,
    ) -> None:
        self.station = station
        self.expected = tuple(sorted(set(expected)))
        self.record = record
        self.scenario = scenario
        self.duration_s = duration_s
        self.t0_ns = t0_ns
        self.rejoiner = rejoiner
        self.screen = screen or Screen()
        self.design_period_s = design_period_s
        session, fleet, drops = station.session, station.fleet, station.drops
        self._controls = transport.LatestCache(
            session, keys.all_agent_controls(fleet), ControlReport, drops
        )
        self._states = transport.LatestCache(
            session, keys.all_agent_states(fleet), AgentState, drops
        )
        self._truth = transport.LatestCache(
            session, keys.plant_truth(fleet), TruthFrame, drops, key_of=lambda _m: 0
        )
        # Without a scenario, the design another ground station published gives d* and w.
        self._design = None
        if record is None:
            self._design = transport.LatestCache(
                session, keys.ground_design(fleet), DesignRecord, drops, key_of=lambda _m: 0
            )
        self.events: list[str] = []
        self.last: MonitorSnapshot | None = None

    def close(self) -> None:
        for cache in (self._controls, self._states, self._truth, self._design):
            if cache is None:
                continue
            try:
                cache.close()
            except Exception:  # closing after the session died must not mask the cause
                pass
        self.screen.close()

    def snapshot(self) -> MonitorSnapshot:
        st = self.station
        statuses = st.statuses()
        truth = self._truth.poll().get(0)
        record = self.record
        if record is None and self._design is not None:
            got = self._design.poll().get(0)
            record = got[0] if got is not None else None
        if self.t0_ns is None:
            self.t0_ns = st.mission_t0_ns(self.expected or None)
        return build_snapshot(
            fleet=st.fleet,
            now_ns=st.clock.now_ns(),
            statuses=statuses,
            controls=self._controls.poll(),
            states=self._states.poll(),
            truth=truth[0] if truth else None,
            truth_recv_ns=truth[1] if truth else None,
            alive=st.alive_agents(),
            expected=self.expected,
            record=record,
            scenario=self.scenario,
            mission_t0_ns=self.t0_ns,
            duration_s=self.duration_s,
            rejoining=self.rejoiner.busy() if self.rejoiner is not None else (),
            events=self.events,
            dropped=st.drops.total,
        )

    def _design_due(self) -> bool:
        st = self.station
        joined = st.listeners_joined()
        if st.design is None:
            return False
        if joined or st.design_published_ns is None:
            return True
        return (st.clock.now_ns() - st.design_published_ns) / NS_PER_S >= self.design_period_s

    def run(self, until_ns: int | None = None) -> MonitorSnapshot:
        """Monitor until the wall clock passes until_ns (None: until the stop event)."""
        st = self.station
        period_s = 0.25 if self.screen.tty else 1.0
        next_draw = 0.0
        try:
            while not st.stop_event.is_set():
                if self.rejoiner is not None:
                    self.rejoiner.step()
                    for text in self.rejoiner.drain_events():
                        stamp = time.strftime("%H:%M:%S")
                        self.events.append(f"{stamp} {text}")
                        self.screen.event(text)
                    del self.events[:-20]
                if self._design_due():
                    st.publish_design()
                now = time.monotonic()
                if now >= next_draw:
                    self.last = self.snapshot()
                    if self.screen.tty:
                        self.screen.frame(self.last)
                    else:
                        self.screen.line(self.last)
                    next_draw = now + period_s
                if until_ns is not None and st.clock.now_ns() >= until_ns:
                    break
                st.stop_event.wait(0.05)
        finally:
            self.last = self.snapshot()
        return self.last
