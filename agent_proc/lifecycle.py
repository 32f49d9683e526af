"""The agent's lifecycle: which fleet command is valid in which state (pure, no I/O).

    starting -> connecting -> waiting_config -> configured
                                   (upload ok)      |  takeoff (arm)
                                                    v
       configured/stopped/landed/error ---> arming ---(1 s of zero setpoints, OFFBOARD)---> taking_off
                                                                                    (altitude) |
                                                                                               v
        start(t0) <= now ----------------------------------------------------------------> ready
                                                                                               |
                                         running <--- resume / neighbours fresh again --- holding
                                            |  ---- hold / a neighbour stale or not alive --->  |
       stop (vehicle HOLD mode): arming/taking_off/ready/running/holding/error -> stopped
       land (vehicle LAND mode): any flying state -> landing -> landed (disarmed)
       a vehicle failure after the command was acked -> error (takeoff, stop or land from there)
       error during a mission (e.g. the vehicle failed safe to HOLD): once the vehicle's
           heartbeat is fresh the agent re-runs takeoff -> start(the same t0) by itself
           (at most once per RECOVER_PERIOD_S, see agent.py) -> running

A `start` before the vehicle is ready is accepted from configured/stopped/landed (the agent
takes off first) and from arming/taking_off (it starts once ready); its t0 may be in the past
(a restarted agent rejoining a running mission: t = now - t0). `holding` is `running` with a
hold in force (commanded, or a stale/lost neighbour); the loop keeps running in both.

Phase is the wire's LifecycleState (swarm.messages), one list for both: the agent never
enters "holding" itself (it is only reported, see Agent.reported_state).
"""

from __future__ import annotations

from swarm.messages import LifecycleState

__all__ = [
    "Phase",
    "FLYING",
    "OFFBOARD_PHASES",
    "refusal",
]

Phase = LifecycleState

# Phases in which the agent streams setpoints (the vehicle is, or is about to be, in OFFBOARD).
OFFBOARD_PHASES = frozenset({"arming", "taking_off", "ready", "running"})
# Phases in which the vehicle may be in the air.
FLYING = frozenset({"arming", "taking_off", "ready", "running", "stopped", "error"})

_TAKEOFF_FROM = frozenset({"configured", "stopped", "landed", "error"})


def refusal(
    kind: str,
    phase: Phase,
    *,
    has_config: bool,
    t0_ns: int | None = None,
    running_t0_ns: int | None = None,
) -> str:
    """Why `kind` is not valid now ("" if it is). Repeats of a command already in force are valid."""
    here = f"(state {phase})"
    if phase in ("starting", "connecting"):
        return f"{kind}: the vehicle is not connected yet {here}"
    if kind == "takeoff":
        if not has_config:
            return f"takeoff: no configuration accepted yet {here}"
        if phase in _TAKEOFF_FROM or phase in ("arming", "taking_off", "ready"):
            return ""
        return f"takeoff: already flying the mission {here}"
    if kind == "start":
        if t0_ns is None:
            return "start: the command has no t0_ns"
        if not has_config:
            return f"start: no configuration accepted yet {here}"
        if phase == "running":
            if running_t0_ns is not None and running_t0_ns != t0_ns:
                return f"start: already running with t0_ns={running_t0_ns}; stop first {here}"
            return ""
        if phase in _TAKEOFF_FROM or phase in ("arming", "taking_off", "ready"):
            return ""
        return f"start: not possible while {phase}"
    if kind == "hold":
        return "" if phase == "running" else f"hold: not running {here}"
    if kind == "resume":
        if phase != "running":
            return f"resume: not running {here}"
        return ""
    if kind == "stop":
        if phase in ("arming", "taking_off", "ready", "running", "stopped", "error"):
            return ""
        return f"stop: not flying {here}"
    if kind == "land":
        if phase in FLYING or phase in ("landing", "landed"):
            return ""
        return f"land: not flying {here}"
    return f"unknown command {kind!r}"
