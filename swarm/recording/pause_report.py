"""The fleet-wide pauses of a run (report.json "pauses") and the mission clock they leave.

From the recorded PauseWish messages (swarm/<fleet>/agent/<id>/pause, swarm.formation.pause):
- each agent's wishes: (agent, since, clear, cause), one per onset;
- the resumes: the distinct anchors (frozen mission time, resume instant) the agents published
  (those at least half of the agents heard after it announced).
A pause is the span from the earliest onset after the previous resume to the next resume
(open if the run ended paused); its cause and agent are those of that earliest wish, and it
names every agent that wished in it. Times are seconds since the mission's t0, like the truth's t.

mission_time() turns the truth's t (wall or sim seconds since t0) into the fleet's mission time
(standing through each pause), the time the desired shape d(t) and the motion are judged on.
Nothing is excluded from the steady state: the pauses are given, not cut out.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from swarm.messages import PauseWish

_NAMED = re.compile(r"neighbours \[([0-9, ]*)\] stale or lost")

__all__ = ["PAUSE_SETTLE_S", "pause_episodes", "mission_time", "pause_lines", "stall_caused_pauses"]


def pause_episodes(wishes: list[PauseWish], t0_ns: int | None) -> list[dict[str, Any]]:
    """report.json's "pauses": [{start_s, end_s, duration_s, mission_s, cause, agent, agents,
    coast_until_s}] (coast_until_s: a pause for silent neighbours coasts until then, None: none)."""
    if t0_ns is None:
        return []
    onsets: dict[tuple[int, int], PauseWish] = {}
    announced: dict[int, tuple[int, set[int]]] = {}  # resume instant -> (frozen, who)
    mine = [w for w in wishes if w.t0_ns == t0_ns]
    for w in mine:
        if w.since_ns and (w.wishing or w.clear_ns is not None):
            onsets.setdefault((w.agent_id, w.since_ns), w)
        if w.anchor_ns > t0_ns:
            announced.setdefault(w.anchor_ns, (w.anchor_mission_ns, set()))[1].add(w.agent_id)
    # A resume is the fleet's when at least half the agents heard after it announced it (an
    # agent back from a freeze may announce one from its stale view, alone, and then the
    # fleet's: swarm.formation.pause).
    anchors: dict[int, int] = {}
    for resume, (frozen, who) in announced.items():
        heard = {w.agent_id for w in mine if w.stamp_ns >= resume}
        if 2 * len(who & heard) >= len(heard):
            anchors[resume] = frozen
    ordered = sorted(onsets.values(), key=lambda w: (w.since_ns, w.agent_id))
    out: list[dict[str, Any]] = []
    previous = t0_ns
    for resume in [*sorted(anchors), None]:
        inside = [w for w in ordered if w.since_ns > previous and (resume is None or w.since_ns < resume)]
        if not inside:
            if resume is not None:
                previous = resume
            continue
        # The agent a pause holds for is not its cause: one back from a freeze finishes the tick
        # it was stopped in and wishes from that stale view (its neighbours not alive in it),
        # stamped before the fleet held for it. So the cause is the earliest wish of the agents
        # the fewest others hold for (the frozen one is named by each of its neighbours; it
        # names them back only once). Its wish still counts among the pause's agents.
        pairs = {(w.agent_id, n) for w in inside for n in _named(w.cause) if n != w.agent_id}
        held_for = {w.agent_id: sum(1 for _by, n in pairs if n == w.agent_id) for w in inside}
        first = min(inside, key=lambda w: (held_for[w.agent_id], w.since_ns, w.agent_id))
        frozen = anchors[resume] if resume is not None else min(w.mission_ns for w in inside)
        out.append({
            "start_s": (first.since_ns - t0_ns) / 1e9,
            "end_s": (resume - t0_ns) / 1e9 if resume is not None else None,
            "duration_s": (resume - first.since_ns) / 1e9 if resume is not None else None,
            "mission_s": frozen / 1e9,
            "cause": first.cause,
            "agent": first.agent_id,
            "agents": sorted({w.agent_id for w in inside}),
            "coast_until_s": (first.coast_until_ns - t0_ns) / 1e9 if first.coast_until_ns is not None else None,
        })
        if resume is not None:
            previous = resume
    return out


def _named(cause: str) -> list[int]:
    """The agents a wish holds for ("neighbours [2, 3] stale or lost", agent_proc.pause_sync)."""
    found = _NAMED.match(cause)
    return [int(x) for x in found[1].split(",") if x.strip()] if found else []


def mission_time(t_s: np.ndarray, pauses: list[dict[str, Any]]) -> np.ndarray:
    """The fleet's mission time at the truth's times t_s (seconds since t0): it runs through a
    pause's coast (the vehicles fly on) and stands from its end at mission_s."""
    t = np.asarray(t_s, dtype=float)
    m = t.copy()
    for p in pauses:
        start, end, frozen = p["start_s"], p["end_s"], p["mission_s"]
        end = np.inf if end is None else end
        coast = p.get("coast_until_s")
        during = (t >= start) & (t < end)
        m[during] = frozen
        if coast is not None:
            m[during] -= np.maximum(coast - t[during], 0.0)
        if np.isfinite(end):
            after = t >= end
            m[after] = frozen + (t[after] - end)
    return m


def pause_lines(pauses: list[dict[str, Any]] | None) -> list[str]:
    if not pauses:
        return []
    lines = [f"fleet pauses: {len(pauses)}"]
    for p in pauses:
        end = f"{p['end_s']:.3f} s ({p['duration_s']:.3f} s)" if p["end_s"] is not None else "the end"
        coast = f", coasting to {p['coast_until_s']:.3f} s" if p.get("coast_until_s") is not None else ""
        lines.append(
            f"  {p['start_s']:.3f} s -> {end}{coast}, mission clock at {p['mission_s']:.3f} s:"
            f" agent {p['agent']}: {p['cause']} (agents {p['agents']})"
        )
    return lines


PAUSE_SETTLE_S = 1.0  # after a resume: the law takes up the shape again (gain 5: ~5 time constants)


def stall_caused_pauses(
    stalls: Sequence[tuple[float, float, float]], pauses: Sequence[dict[str, Any]], end_s: float,
    lead_s: float, settle_s: float = PAUSE_SETTLE_S,
) -> list[tuple[float, float, float]]:
    """The fleet pauses (report.json "pauses") that began inside a stall of the machine (every
    agent saw its neighbours go stale because the machine froze, not because one failed), as
    stall intervals of their own: from the pause's start to settle_s after its resume (or to
    end_s when it never resumed). lead_s: how early before a stall's interval a pause may
    begin and still count (the report's stall settle). Gap 0: they add nothing to the longest
    freeze (swarm.recording.report uses them for its figure outside the machine's stalls)."""
    out = []
    for p in pauses:
        start = p["start_s"]
        if any(a - lead_s <= start <= b for a, b, _gap in stalls):
            end = p["end_s"] + settle_s if p["end_s"] is not None else end_s
            out.append((float(start), float(end), 0.0))
    return out
