"""Progress of a run for the terminal: mission time of total, fleet state counts, max edge error
and loop rate, read from the agents' status and control reports on the launcher's session.

On a TTY one line is redrawn in place (every REDRAW_S); piped, a plain line is printed every
PIPED_S, so a log or CI shows the run moving at least that often.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter
from typing import Any, TextIO

import msgspec

from swarm.net import keys

__all__ = ["Progress", "progress_line", "REDRAW_S", "PIPED_S"]

REDRAW_S = 0.5
PIPED_S = 2.0


class _Status(msgspec.Struct):
    agent_id: int
    state: str
    loop_rate_hz: float = 0.0


class _Edge(msgspec.Struct):
    error_m: float


class _Control(msgspec.Struct):
    agent_id: int
    t_s: float | None = None
    edges: list[_Edge] = []
    phase: int = 0


_status_decoder = msgspec.json.Decoder(_Status)
_control_decoder = msgspec.json.Decoder(_Control)
_BAD = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)


def progress_line(
    t_s: float | None,
    total_s: float,
    states: dict[int, str],
    max_error_m: float | None,
    loop_rate_hz: float | None,
    phase: int = 0,
) -> str:
    """e.g. "t 12.3/20 s | 4 running | max |e| 0.021 m | loop 49.8 Hz" ("-" for unknowns;
    "t 12.3/20 s | phase 2 | ..." once a phased mission is past its base)."""
    t_text = "-" if t_s is None else f"{max(t_s, 0.0):.1f}"
    counts = Counter(states.values())
    fleet = ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) or "no agent heard yet"
    err = "-" if max_error_m is None else f"{max_error_m:.3f}"
    rate = "-" if loop_rate_hz is None else f"{loop_rate_hz:.1f}"
    where = f" | phase {phase}" if phase else ""
    return f"t {t_text}/{total_s:g} s{where} | {fleet} | max |e| {err} m | loop {rate} Hz"


class Progress:
    """Subscribes on `session`; call tick() often (it prints when due) and close() at the end."""

    def __init__(
        self,
        session: Any,
        fleet: str,
        total_s: float,
        stream: TextIO | None = None,
        *,
        tty: bool | None = None,
        clock=time.monotonic,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.period_s = REDRAW_S if self.tty else PIPED_S
        self.total_s = total_s
        self._clock = clock
        self._lock = threading.Lock()
        self._states: dict[int, str] = {}
        self._rates: dict[int, float] = {}
        self._errors: dict[int, float] = {}
        self._t_s: float | None = None
        self._phase = 0
        self._last_print: float | None = None
        self._width = 0
        self._subs = [
            session.declare_subscriber(keys.all_agent_status(fleet), self._on_status),
            session.declare_subscriber(keys.all_agent_controls(fleet), self._on_control),
        ]

    def _on_status(self, sample: Any) -> None:
        try:
            st = _status_decoder.decode(sample.payload.to_bytes())
        except _BAD:
            return
        with self._lock:
            self._states[st.agent_id] = st.state
            if st.loop_rate_hz > 0:
                self._rates[st.agent_id] = st.loop_rate_hz

    def _on_control(self, sample: Any) -> None:
        try:
            c = _control_decoder.decode(sample.payload.to_bytes())
        except _BAD:
            return
        with self._lock:
            if c.t_s is not None:
                self._t_s = c.t_s if self._t_s is None else max(self._t_s, c.t_s)
            if c.edges:
                self._errors[c.agent_id] = max(abs(e.error_m) for e in c.edges)
            self._phase = max(self._phase, c.phase)

    def line(self) -> str:
        with self._lock:
            return progress_line(
                self._t_s,
                self.total_s,
                dict(self._states),
                max(self._errors.values()) if self._errors else None,
                min(self._rates.values()) if self._rates else None,
                self._phase,
            )

    def tick(self) -> None:
        now = self._clock()
        if self._last_print is not None and now - self._last_print < self.period_s:
            return
        self._last_print = now
        text = self.line()
        if self.tty:
            pad = " " * max(self._width - len(text), 0)
            self._width = len(text)
            self.stream.write(f"\r{text}{pad}")
        else:
            self.stream.write(f"progress: {text}\n")
        self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self.tty and self._last_print is not None:
            self.stream.write("\n")
            self.stream.flush()
