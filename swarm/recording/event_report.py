"""The faults section of a run's report: the fleet events recorded on swarm/<fleet>/events
(faults applied, processes that died, were started again and came back) and, from the truth,
how long the formation took to reconverge after each incident.

An incident is a fault (or an agent's own death) until the fleet can be whole again: a stop until
the agent's cont, an isolate until its rejoin, a kill or a death until the agent is "recovered"
(running in the mission after a respawn or a restart), a cont or a restart's recovery at once. It reconverged at the first truth
frame from the incident's end from which the worst edge error stays below RECONVERGED_TOL_M for
RECONVERGED_HOLD_S. `judged` is the steady state after the last incident reconverged (at least
MIN_JUDGED_S long): what `swarm run` judges a fault run on instead of the last half of the run.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm.recording.rundata import RunData

__all__ = ["fault_section", "fault_lines", "RECONVERGED_TOL_M", "RECONVERGED_HOLD_S"]

RECONVERGED_TOL_M = 0.1
RECONVERGED_HOLD_S = 1.0
MIN_JUDGED_S = 2.0


def _t(run: RunData, stamp_ns: int) -> float | None:
    if run.t0_ns is None or stamp_ns < run.t0_ns:
        return None
    return round((stamp_ns - run.t0_ns) / 1e9, 9)


def _reconverged_at(t: np.ndarray, worst: np.ndarray, since_s: float) -> float | None:
    """The first frame time >= since_s from which worst < tol for RECONVERGED_HOLD_S (None: never)."""
    ok = worst < RECONVERGED_TOL_M
    idx = np.nonzero(t >= since_s)[0]
    for i in idx:
        if not ok[i]:
            continue
        j = np.searchsorted(t, t[i] + RECONVERGED_HOLD_S, side="right")
        if j > t.size - 1 and t[-1] < t[i] + RECONVERGED_HOLD_S:
            return None  # the run ended before it could hold that long
        if ok[i:j].all():
            return float(t[i])
    return None


def fault_section(run: RunData, geo: Any) -> dict[str, Any] | None:
    """report.json's "faults" (None: no events recorded)."""
    if not run.events:
        return None
    events = []
    for ev in run.events:
        events.append({
            "t_s": _t(run, ev.stamp_ns), "stamp_ns": ev.stamp_ns, "kind": ev.kind, "process": ev.process,
            "agent": ev.agent, "action": ev.action, "exit_code": ev.exit_code, "detail": ev.detail,
        })
    t = geo.t if geo is not None else np.zeros(0)
    worst = np.abs(geo.errors).max(axis=1) if geo is not None and geo.t.size else np.zeros(0)
    incidents = []
    for k, ev in enumerate(events):
        starts = ev["kind"] == "fault" and ev["action"] in ("stop", "kill", "restart", "isolate")
        died = ev["kind"] == "exit" and not (ev["detail"] or "").startswith("fault")
        if not (starts or died) or ev["t_s"] is None:
            continue
        agent = ev["agent"]
        want = {"stop": ("fault", "cont"), "isolate": ("fault", "rejoin")}.get(ev["action"], ("recovered", ""))
        end = next(
            (e for e in events[k + 1:] if e["agent"] == agent and (e["kind"], e["action"] if e["kind"] == "fault" else "") == want),
            None,
        )
        inc: dict[str, Any] = {
            "t_s": ev["t_s"], "agent": agent, "what": ev["action"] if starts else "died",
            "back_s": end["t_s"] if end is not None else None,
            "back_after_s": (end["t_s"] - ev["t_s"]) if end is not None and end["t_s"] is not None else None,
            "reconverged_s": None, "reconverged_after_s": None,
        }
        if end is not None and end["t_s"] is not None and t.size:
            at = _reconverged_at(t, worst, end["t_s"])
            if at is not None:
                inc["reconverged_s"] = at
                inc["reconverged_after_s"] = round(at - ev["t_s"], 6)
        incidents.append(inc)
    judged = None
    if incidents and t.size and all(i["reconverged_s"] is not None for i in incidents):
        start = max(max(i["reconverged_s"] for i in incidents), float(t[0] + (t[-1] - t[0]) / 2.0))
        window = t >= start
        if t[-1] - start >= MIN_JUDGED_S and window.any():
            judged = {
                "steady_state_max_abs_error_m": float(worst[window].max()),
                "steady_state_from_s": float(start),
            }
    return {
        "events": events,
        "incidents": incidents,
        "deaths": [e for e in events if e["kind"] == "exit"],
        "judged": judged,
    }


def fault_lines(section: dict[str, Any] | None) -> list[str]:
    """Summary lines of the faults section."""
    if not section:
        return []
    lines = []
    for e in section["events"]:
        when = f"t = {e['t_s']:.3f} s" if e["t_s"] is not None else "before t0"
        what = e["action"] or (f"exit code {e['exit_code']}" if e["kind"] == "exit" else "")
        lines.append(f"event {when}: " + " ".join(w for w in (e["kind"], e["process"], what, e["detail"]) if w))
    for i in section["incidents"]:
        back = f"back after {i['back_after_s']:.2f} s" if i["back_after_s"] is not None else "not back"
        conv = (f", reconverged {i['reconverged_after_s']:.2f} s after it" if i["reconverged_after_s"] is not None
                else ", not reconverged")
        lines.append(f"fault {i['what']} agent {i['agent']} at t = {i['t_s']:.3f} s: {back}{conv}")
    return lines
