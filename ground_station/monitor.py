"""Live monitor: the fleet's snapshot rendered as a full-screen table or plain lines.

`render_screen` / `summary_line` (snapshot in, text out) are pure functions over the
snapshot that ground_station.snapshot.build_snapshot makes of the messages, unit-tested
without Zenoh. `Monitor` is the thin loop around them: it polls the caches, runs the rejoiner
(and the reformer), re-publishes the design, and writes a frame. On a TTY the frame is redrawn in place with ANSI escapes (no curses); otherwise one
summary line per second goes out (CI, logs), plus one line per event.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterable
from typing import IO, Any

from ground_station.results import format_table
from ground_station.snapshot import MonitorSnapshot, build_snapshot
from swarm.clock import NS_PER_S
from swarm.messages import AgentState, ControlReport, DesignRecord, TruthFrame
from swarm.net import keys, transport

__all__ = [
    "render_screen",
    "summary_line",
    "progress_bar",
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
        reformer: Any = None,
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
        self.reformer = reformer  # ground_station.reform.Reformer, stepped after the rejoiner
        self.screen = screen or Screen()
        self.design_period_s = design_period_s
        session, fleet, drops = station.session, station.fleet, station.drops
        with contextlib.ExitStack() as caches:
            keep = caches.enter_context
            self._controls = keep(
                transport.LatestCache(session, keys.all_agent_controls(fleet), ControlReport, drops)
            )
            self._states = keep(
                transport.LatestCache(session, keys.all_agent_states(fleet), AgentState, drops)
            )
            self._truth = keep(
                transport.LatestCache(
                    session, keys.plant_truth(fleet), TruthFrame, drops, key_of=lambda _m: 0
                )
            )
            # Without a scenario, the design another ground station published gives d* and w.
            self._design = None
            if record is None:
                self._design = keep(
                    transport.LatestCache(
                        session, keys.ground_design(fleet), DesignRecord, drops, key_of=lambda _m: 0
                    )
                )
            self._caches = caches.pop_all()
        self.events: list[str] = []
        self.last: MonitorSnapshot | None = None

    def close(self) -> None:
        try:
            self._caches.close()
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
                for helper in (self.rejoiner, self.reformer):
                    if helper is None:
                        continue
                    helper.step()
                    for text in helper.drain_events():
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
