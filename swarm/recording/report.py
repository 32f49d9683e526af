"""The metrics of a recorded run (report.json), and the judgement of convergence.

Everything is measured from the recording itself, as swarm.recording.rundata reads it:
- the formation from the ground truth: e_k(t) = ||z_k(t)|| - (1 + s(t)) d_k*;
- the loop from the agents' control reports (absent in a one-process simulation: null values);
- message counts, missing sequence numbers and undecodable messages per topic.
The command line front-end is swarm.commands.report (`swarm report FILE [--json]`).

The mission is the truth with t >= 0, up to the first stop/land command after the start (when
one is recorded). "The last half of the run" is t >= t_first + (t_last - t_first) / 2 of it.
Measured angular velocity: the rotation of the formation's relative vectors z_k between
consecutive truth frames (the best-fit rotation of the unit vectors: atan2 of the summed cross
and dot products in 2D, Kabsch in 3D), summed over the last half and divided by its duration.
2D sign: positive from axis 1 (north) toward axis 2 (east), as in the scenario.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm.formation import scaling
from swarm.messages import DesignRecord
from swarm.recording.event_report import fault_lines, fault_section
from swarm.recording.pause_report import (
    mission_time,
    pause_episodes,
    pause_lines,
    stall_caused_pauses,
)
from swarm.recording.phase_report import desired_for_pairs, mission_of, phase_lines, phase_section
from swarm.recording.recovery_report import recovery_lines, recovery_section
from swarm.recording.rundata import RunData, load_run
from swarm.recording.safety_report import safety_lines, safety_section
from swarm.recording.timing import lockstep_summary

__all__ = [
    "Geometry",
    "STALL_GAP_S",
    "STALL_SETTLE_S",
    "build_report",
    "convergence_failure",
    "edge_geometry",
    "format_report",
    "freeze_allowance_m",
    "stall_intervals",
]


def _pct(values: list[float] | np.ndarray, q: float, scale: float = 1.0) -> float | None:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return None
    return float(np.percentile(arr, q)) * scale


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass
class Geometry:
    """The truth turned into edge quantities, all over the mission-time samples."""

    t: np.ndarray  # (K,)
    lengths: np.ndarray  # (K, E) ||z_k||
    desired: np.ndarray  # (K, E) d_k(t)
    errors: np.ndarray  # (K, E) e_k
    z: np.ndarray  # (K, E, 3) z_k = p_tail - p_head, NED
    scale: np.ndarray  # (K,) 1 + s(t)
    d_star: np.ndarray  # (E,)
    steady: np.ndarray  # (K,) bool, the last half
    mission_t: np.ndarray | None = None  # (K,) the fleet's mission time (standing in pauses)


def edge_geometry(run: RunData) -> Geometry | None:
    """Edge lengths, desired distances and errors from the truth, or None if not computable."""
    design = run.design
    if design is None or run.truth_pos.shape[0] == 0:
        return None
    index = {ident: i for i, ident in enumerate(run.ids)}
    used = {e.tail for e in design.edges} | {e.head for e in design.edges}
    missing = sorted(used - set(index))
    if missing:
        run.warnings.append(f"design agents {missing} are not in the truth")
        return None
    tails = np.array([index[e.tail] for e in design.edges])
    heads = np.array([index[e.head] for e in design.edges])
    d_star = np.array([e.distance for e in design.edges], dtype=float)
    t = run.truth_t
    mt = mission_time(t, pause_episodes(run.pause_wishes, run.t0_ns))  # d(t) stands in a pause
    z = run.truth_pos[:, tails, :] - run.truth_pos[:, heads, :]
    lengths = np.linalg.norm(z, axis=2)
    scale = np.asarray(scaling.scale_of_t(design.scaling, mt), dtype=float).reshape(t.shape)
    desired = scale[:, None] * d_star[None, :]
    if (mission := mission_of(design, run.warnings)) is not None:  # phases: the shape of each instant
        desired = desired_for_pairs(mission, mission.edges[:, 0], mission.edges[:, 1], mt)
        scale = np.sum(desired * d_star, axis=1) / float(np.sum(d_star**2))
    half = t[0] + (t[-1] - t[0]) / 2.0
    return Geometry(
        t=t,
        lengths=lengths,
        desired=desired,
        errors=lengths - desired,
        z=z,
        scale=scale,
        d_star=d_star,
        steady=t >= half,
        mission_t=mt,
    )


def _rotation_steps(z: np.ndarray, dims: int) -> np.ndarray:
    """Per step between consecutive frames, the best-fit rotation of the unit edge vectors.

    2D: (K-1,) signed angle in the north-east plane; 3D: (K-1, 3) rotation vectors (NED).
    """
    u = z / np.linalg.norm(z, axis=2, keepdims=True)
    a, b = u[:-1], u[1:]
    if dims == 2:
        cross = np.sum(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], axis=1)
        dot = np.sum(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1], axis=1)
        return np.arctan2(cross, dot)
    out = np.zeros((a.shape[0], 3))
    for k in range(a.shape[0]):
        h = a[k].T @ b[k]  # sum of a_i b_i^T
        uu, _, vt = np.linalg.svd(h)
        sign = np.sign(np.linalg.det(vt.T @ uu.T)) or 1.0
        r = vt.T @ np.diag([1.0, 1.0, sign]) @ uu.T  # b ~ R a
        angle = math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0)))
        if angle < 1e-12:
            continue
        axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
        out[k] = axis / (2.0 * math.sin(angle)) * angle
    return out


STALL_GAP_S = 0.06  # three 50 Hz periods without a truth frame or without an agent's tick
STALL_SETTLE_S = 0.3  # gain 5: what a 0.1 s freeze leaves has decayed ~5x after 0.3 s


def stall_intervals(
    series_ns: Iterable[Sequence[int] | np.ndarray],
    t0_ns: int,
    gap_s: float = STALL_GAP_S,
    settle_s: float = STALL_SETTLE_S,
) -> list[tuple[float, float, float]]:
    """(start, end, gap) in mission seconds after each stall of the machine.

    A series is the truth stamps (the plant did not run) or one agent's tick stamps (its
    vehicle flew its last command meanwhile); a gap of more than gap_s between consecutive
    stamps is a stall, and its interval lasts until settle_s after the gap ended.
    """
    out: list[tuple[float, float, float]] = []
    for stamps in series_ns:
        arr = np.sort(np.asarray(stamps, dtype=np.int64))
        if arr.size < 2:
            continue
        gaps = np.diff(arr)
        for i in np.flatnonzero(gaps > gap_s * 1e9):
            out.append(
                (
                    float(arr[i] - t0_ns) / 1e9,
                    float(arr[i + 1] - t0_ns) / 1e9 + settle_s,
                    float(gaps[i]) / 1e9,
                )
            )
    return sorted(out)


def freeze_allowance_m(t_s: np.ndarray, z: np.ndarray, longest_gap_s: float, h_s: float = 0.1) -> float:
    """The edge error a freeze of longest_gap_s explains: 0.5 max|z''| T^2.

    Frozen, both ends of an edge fly their last commands while z keeps its acceleration z''
    (scaling and rotation). z'' is the second difference of the truth's edge vectors (K, E, 3)
    resampled every h_s (wider than the 20 ms command steps, whose kinks are not the motion).
    """
    if t_s.size < 5 or longest_gap_s <= 0 or t_s[-1] - t_s[0] < 3 * h_s:
        return 0.0
    grid = np.arange(t_s[0], t_s[-1], h_s)
    flat = z.reshape(z.shape[0], -1)
    zr = np.stack([np.interp(grid, t_s, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    acc = (zr[2:] - 2 * zr[1:-1] + zr[:-2]) / h_s**2
    acc = acc.reshape(acc.shape[0], *z.shape[1:])
    return float(0.5 * np.max(np.linalg.norm(acc, axis=-1)) * longest_gap_s**2)


def _stalls(run: RunData, geo: Geometry, worst: np.ndarray) -> dict[str, Any]:
    """Where the machine did not run the loop, and the steady-state error outside it."""
    # Mission time of the stamps: from t0, or (a run without a start command, e.g. swarm sim)
    # the truth's own mission time.
    if run.t0_ns is not None:
        origin_ns = run.t0_ns
    else:
        origin_ns = int(np.median(run.truth_stamp_ns - np.round(run.truth_t * 1e9).astype(np.int64)))
    series = [run.truth_stamp_ns] + [loop.stamp_ns for loop in run.loops.values()]
    steady_t = geo.t[geo.steady]
    lo, hi = float(steady_t[0]), float(steady_t[-1])
    machine = stall_intervals(series, origin_ns)
    if run.t0_ns is not None and run.pause_wishes:
        machine += stall_caused_pauses(machine, pause_episodes(run.pause_wishes, run.t0_ns), hi, STALL_SETTLE_S)
    stalls = [s for s in machine if s[1] >= lo and s[0] <= hi]
    keep = np.ones(steady_t.size, dtype=bool)
    for a, b, _gap in stalls:
        keep &= ~((steady_t >= a) & (steady_t <= b))
    worst = worst[geo.steady]  # the per-frame max |e|, in the last half
    longest = max((g for _a, _b, g in stalls), default=0.0)
    st = geo.steady
    return {
        "count": len(stalls),
        "longest_s": longest,
        "excluded_fraction": float(1.0 - keep.mean()),
        "steady_state_max_abs_error_m_outside": float(worst[keep].max()) if keep.any() else None,
        "freeze_allowance_m": freeze_allowance_m(geo.t[st], geo.z[st], longest),
    }


def _formation(run: RunData, geo: Geometry, settle_tol_m: float | None) -> dict[str, Any]:
    design = run.design
    assert design is not None
    abs_e = np.abs(geo.errors)
    worst = abs_e.max(axis=1)
    steady = geo.steady
    tol = settle_tol_m if settle_tol_m is not None else 0.02 * float(geo.d_star.min())
    above = np.nonzero(worst > tol)[0]
    if above.size == 0:
        settling = float(geo.t[0])
    elif above[-1] + 1 < geo.t.size:
        settling = float(geo.t[above[-1] + 1])
    else:
        settling = None

    # Angular velocity and centroid over the steps that lie in the last half.
    step_in = steady[1:] & steady[:-1]
    dt = np.diff(geo.t)
    span = float(np.sum(dt[step_in]))
    dims = design.dims
    steps = _rotation_steps(geo.z, dims) if geo.t.size > 1 else np.zeros(0)
    w_design = design.angular_velocity
    if dims == 2:
        w_design_val: Any = float(w_design if not isinstance(w_design, list) else w_design[-1])
        measured: Any = float(np.sum(steps[step_in]) / span) if span > 0 else None
        w_nominal = w_design_val
    else:
        w_vec = np.asarray(w_design if isinstance(w_design, list) else [0, 0, w_design], float)
        w_design_val = [float(x) for x in w_vec]
        w_nominal = float(np.linalg.norm(w_vec))
        measured = None
        if span > 0:
            vec = np.sum(steps[step_in], axis=0) / span
            measured = float(np.linalg.norm(vec))
    # Constant mu_omega makes the rate w / (1 + s(t)) (docs/paper-notes.md item 7) unless
    # compensated.
    mid_scale = (geo.scale[1:] + geo.scale[:-1]) / 2.0
    if span > 0:
        factor = 1.0 if design.scale_compensated_rotation else 1.0 / mid_scale[step_in]
        dm = np.diff(geo.mission_t) if geo.mission_t is not None else dt  # no rotation in a pause
        expected = float(np.sum(w_nominal * factor * dm[step_in]) / span)
    else:
        expected = None

    centroid = run.truth_pos.mean(axis=1)
    vel = np.diff(centroid, axis=0) / dt[:, None] if geo.t.size > 1 else np.zeros((0, 3))
    v_design = np.asarray(design.velocity, dtype=float)
    speeds = np.linalg.norm(vel[step_in], axis=1) if span > 0 else np.zeros(0)

    measured_scale = np.sum(geo.lengths * geo.d_star, axis=1) / float(np.sum(geo.d_star**2))
    scale_err = measured_scale - geo.scale
    return {
        "steady_state_max_abs_error_m": float(abs_e[steady].max()),
        # The machine's stalls in the last half: the error outside them, and what the longest
        # freeze explains (the error a shared, overloaded machine adds to the controller's).
        "machine_stalls": _stalls(run, geo, worst),
        "rms_error_m": float(np.sqrt(np.mean(geo.errors[steady] ** 2))),
        "max_abs_error_m": float(abs_e.max()),
        "initial_max_abs_error_m": float(worst[0]),
        "final_max_abs_error_m": float(worst[-1]),
        "settling_time_s": settling,
        "settling_threshold_m": tol,
        "steady_state_from_s": float(geo.t[steady][0]),
        "per_edge_steady_state_max_abs_error_m": {
            f"{e.id}:{e.tail}-{e.head}": float(abs_e[steady, k].max())
            for k, e in enumerate(design.edges)
        },
        "angular_velocity_rad_s": {
            "design": w_design_val,
            "expected_mean": expected,
            "measured": measured,
            "scale_compensated": design.scale_compensated_rotation,
        },
        "centroid_velocity": {
            "design_body_m_s": [float(x) for x in v_design],
            "design_speed_m_s": float(np.linalg.norm(v_design)),
            "measured_speed_m_s": float(np.mean(speeds)) if speeds.size else None,
            "measured_mean_velocity_ned_m_s": [float(x) for x in np.mean(vel[step_in], axis=0)]
            if speeds.size
            else None,
        },
        "scale": {
            "kind": type(design.scaling).__name__.removeprefix("Scaling").lower(),
            "steady_state_max_abs_error": float(np.max(np.abs(scale_err[steady]))),
            "rms_error": float(np.sqrt(np.mean(scale_err[steady] ** 2))),
            "max_abs_error": float(np.max(np.abs(scale_err))),
            "design_min": float(geo.scale.min()),
            "design_max": float(geo.scale.max()),
            "measured_min": float(measured_scale.min()),
            "measured_max": float(measured_scale.max()),
        },
    }


def _design_from_scenario(scenario: Any, run: RunData) -> DesignRecord | None:
    """The design of a swarm.formation.scenario.Scenario, when the recording holds none (the formation
    core designs it the way the ground station does)."""
    if not hasattr(scenario, "positions_m"):
        return None
    from swarm.errors import SwarmError

    try:
        from swarm.formation.design import design_formation
        from swarm.formation.plan import make_design_record

        design = make_design_record(scenario, design_formation(scenario), "report")
    except (ImportError, SwarmError) as exc:
        run.warnings.append(f"no recorded design, and the scenario's cannot be made: {exc}")
        return None
    run.warnings.append("no recorded design: using the scenario's (designed again here)")
    return design


def _no_formation() -> dict[str, Any]:
    """The formation keys with null values (no design or no truth): consumers can still .get."""
    return {
        "steady_state_max_abs_error_m": None,
        "rms_error_m": None,
        "max_abs_error_m": None,
        "initial_max_abs_error_m": None,
        "final_max_abs_error_m": None,
        "settling_time_s": None,
        "settling_threshold_m": None,
        "steady_state_from_s": None,
        "per_edge_steady_state_max_abs_error_m": {},
        "angular_velocity_rad_s": {
            "design": None,
            "expected_mean": None,
            "measured": None,
            "scale_compensated": None,
        },
        "centroid_velocity": {
            "design_body_m_s": None,
            "design_speed_m_s": None,
            "measured_speed_m_s": None,
            "measured_mean_velocity_ned_m_s": None,
        },
        "scale": None,
    }


def _loop(run: RunData) -> dict[str, Any]:
    rates, missed, total = [], 0, 0
    compute, age, nb_age, periods = [], [], [], []
    per_agent = {}
    for ident, loop in sorted(run.loops.items()):
        t_s = np.asarray(loop.t_s, dtype=float)
        running = np.isfinite(t_s)
        stamps = np.asarray(loop.stamp_ns, dtype=np.int64)[running]
        seqs = np.asarray(loop.seq, dtype=np.int64)[running]
        rate = None
        if stamps.size >= 2 and stamps[-1] > stamps[0]:
            # Ticks by sequence number, so a report the recording missed does not count as a
            # slower loop (a restart, where seq goes back, falls back to counting reports).
            ticks = seqs[-1] - seqs[0] if np.all(np.diff(seqs) > 0) else stamps.size - 1
            rate = float(ticks) / ((stamps[-1] - stamps[0]) / 1e9)
            rates.append(rate)
        m = np.asarray(loop.missed, dtype=bool)[running]
        missed += int(m.sum())
        total += int(m.size)
        compute += list(np.asarray(loop.compute_s)[running])
        age += list(np.asarray(loop.data_age_s)[running])
        periods += list(np.asarray(loop.period_s)[running][1:])
        nb_age += loop.neighbour_age_s
        per_agent[str(ident)] = {
            "reports": len(loop.stamp_ns),
            "running_reports": int(running.sum()),
            "rate_hz": _f(rate),
            "deadline_missed": int(m.sum()),
        }
    wire = run.state_latency_ns
    return {
        "agents_reporting": len(run.loops),
        "rate_hz_min": _f(min(rates)) if rates else None,
        "rate_hz_median": _f(float(np.median(rates))) if rates else None,
        "deadline_miss_ratio": (missed / total) if total else None,
        # neighbour-state stamp -> control instant (what the law saw), else wire latency
        "latency_ms": {
            "p50": _pct(nb_age, 50, 1e3) if nb_age else _pct(wire, 50, 1e-6),
            "p99": _pct(nb_age, 99, 1e3) if nb_age else _pct(wire, 99, 1e-6),
            "source": "neighbour_stamp_to_control" if nb_age else ("state_wire" if wire else None),
        },
        "data_age_ms": {"p50": _pct(age, 50, 1e3), "p99": _pct(age, 99, 1e3)},
        "state_wire_latency_ms": {"p50": _pct(wire, 50, 1e-6), "p99": _pct(wire, 99, 1e-6)},
        "compute_ms": {"p50": _pct(compute, 50, 1e3), "p99": _pct(compute, 99, 1e3)},
        "period_ms": {"p50": _pct(periods, 50, 1e3), "p99": _pct(periods, 99, 1e3)},
        "per_agent": per_agent,
    }


def _messages(run: RunData) -> dict[str, dict[str, int]]:
    return {
        topic: {
            "count": count,
            "gaps": run.gaps.gaps.get(topic, 0),
            "reordered": run.gaps.reordered.get(topic, 0),
            "undecodable": run.undecodable.get(topic, 0),
        }
        for topic, count in sorted(run.counts.items())
    }


def build_report(
    mcap_path: str | Path,
    scenario: Any = None,
    *,
    settle_tol_m: float | None = None,
    run: RunData | None = None,
) -> dict[str, Any]:
    """The report.json of a run (docs/design.md keys, and more).

    scenario: optional; a DesignRecord replaces the recorded design; a swarm.formation.scenario.Scenario
    names the run and supplies the design only when none was recorded (the recording's design
    is authoritative). A run without a design or
    without truth gets the formation keys with null values, and a warning.
    """
    run = run if run is not None else load_run(mcap_path)
    if isinstance(scenario, DesignRecord):
        run.design = scenario
    elif run.design is None and scenario is not None:
        run.design = _design_from_scenario(scenario, run)
    design = run.design
    name = design.scenario if design is not None else None
    if scenario is not None and not isinstance(scenario, DesignRecord):
        name = getattr(scenario, "name", None) or name
    if design is None:
        run.warnings.append("no design in the recording (ground/design channel or metadata)")
    geo = edge_geometry(run)
    if geo is None and run.truth_pos.shape[0] == 0:
        run.warnings.append("no ground truth after the start: formation metrics are null")
    formation = _formation(run, geo, settle_tol_m) if geo is not None else _no_formation()
    if geo is not None:
        duration = float(geo.t[-1] - min(geo.t[0], 0.0))
    elif run.first_log_ns is not None and run.last_log_ns is not None:
        duration = (run.last_log_ns - run.first_log_ns) / 1e9
    else:
        duration = 0.0
    n_agents = len(design.positions) if design is not None else len(run.ids) or len(run.loops)
    messages = _messages(run)
    recorder = run.metadata.get("recorder_summary")
    mission = mission_of(design) if geo is not None else None
    return _jsonable(
        {
            "scenario": name,
            "file": str(mcap_path),
            "agents": n_agents,
            "dims": design.dims if design is not None else None,
            "duration_s": duration,
            "t0_ns": run.t0_ns,
            "truth_frames": int(run.truth_t.size),
            "formation": formation,
            "phases": phase_section(run, mission) if mission is not None else None,
            "pauses": pause_episodes(run.pause_wishes, run.t0_ns),
            "safety": safety_section(run),
            "faults": fault_section(run, geo),
            "recovery": recovery_section(run),
            "loop": _loop(run),
            "messages": messages,
            "messages_total": {
                "count": sum(m["count"] for m in messages.values()),
                "gaps": sum(m["gaps"] for m in messages.values()),
                "undecodable": sum(m["undecodable"] for m in messages.values()),
            },
            "recorder": json.loads(recorder["json"]) if recorder and "json" in recorder else None,
            "lockstep": lockstep_summary(mcap_path),
            "truncated": run.read_state.truncated,
            "warnings": list(dict.fromkeys(run.warnings)),
        }
    )


def convergence_failure(form: dict, tol_m: float) -> str:
    """Why the run did not converge ('' if it did), from the report's formation section.

    A steady-state max |e| below tol_m converged. Above it, the run is judged outside the
    machine's stalls (report formation.machine_stalls: a freeze of the machine makes the
    vehicles fly their last commands, which no controller can help): the maximum there must be
    < tol_m, the raw maximum no more than tol_m plus what the longest freeze explains, and the
    stalls may not cover half the window.
    """
    error = form.get("steady_state_max_abs_error_m")
    if error is None:
        return "no steady-state error: no truth or no design recorded"
    if error < tol_m:
        return ""
    stalls = form.get("machine_stalls") or {}
    if not stalls.get("count"):
        return f"steady-state max |e| {error:.4g} m, tolerance {tol_m:g} m"
    outside = stalls.get("steady_state_max_abs_error_m_outside")
    if stalls.get("excluded_fraction", 1.0) >= 0.5 or outside is None:
        return (
            f"the machine stalled through {100 * stalls.get('excluded_fraction', 1.0):.0f}% of the"
            f" steady-state window ({stalls['count']} stalls): nothing to judge"
        )
    if not outside < tol_m:
        return f"steady-state max |e| {outside:.4g} m outside the machine's stalls, tolerance {tol_m:g} m"
    allowance = stalls.get("freeze_allowance_m") or 0.0
    if not error < tol_m + allowance:
        return (
            f"steady-state max |e| {error:.4g} m, more than the tolerance {tol_m:g} m plus the"
            f" {allowance:.3g} m the longest freeze ({1e3 * stalls['longest_s']:.0f} ms) explains"
        )
    return ""


def _fmt(x: Any, unit: str = "", digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}{unit}"
    return f"{x}{unit}"


def _stall_line(st: dict[str, Any]) -> str:
    if not st["count"]:
        return "  machine stalls: none (no gap > 60 ms in the truth or any agent's ticks)"
    return (
        f"  machine stalls: {st['count']} (longest {_fmt(st['longest_s'] * 1e3, ' ms', 3)}): max |e|"
        f" {_fmt(st['steady_state_max_abs_error_m_outside'], ' m')} outside them"
        f" ({100 * st['excluded_fraction']:.0f}% left out); a freeze that long explains"
        f" {_fmt(st['freeze_allowance_m'], ' m')}"
    )


def format_report(rep: dict[str, Any]) -> str:
    """A short human summary of a report dict."""
    lines = [
        f"scenario {rep['scenario']}: {rep['agents']} agents, {_fmt(rep['duration_s'], ' s')}"
        f", {rep['truth_frames']} truth frames"
    ]
    f = rep["formation"]
    if f["steady_state_max_abs_error_m"] is not None:
        w = f["angular_velocity_rad_s"]
        v = f["centroid_velocity"]
        s = f["scale"]
        lines += [
            "formation (truth):",
            f"  steady-state max |e| {_fmt(f['steady_state_max_abs_error_m'], ' m')}"
            f"  (t >= {_fmt(f['steady_state_from_s'], ' s')}), rms {_fmt(f['rms_error_m'], ' m')}",
            _stall_line(f["machine_stalls"]),
            f"  initial max |e| {_fmt(f['initial_max_abs_error_m'], ' m')}, settling time"
            f" {_fmt(f['settling_time_s'], ' s')} (|e| < {_fmt(f['settling_threshold_m'], ' m')})",
            f"  angular velocity: design {w['design']}, expected {_fmt(w['expected_mean'])},"
            f" measured {_fmt(w['measured'])} rad/s",
            f"  centroid speed: design {_fmt(v['design_speed_m_s'], ' m/s')},"
            f" measured {_fmt(v['measured_speed_m_s'], ' m/s')}",
            f"  scale ({s['kind']}): design {_fmt(s['design_min'])}..{_fmt(s['design_max'])},"
            f" max |measured - design| {_fmt(s['steady_state_max_abs_error'])}",
        ]
    if rep.get("phases"):
        lines += phase_lines(rep["phases"])
    lines += safety_lines(rep.get("safety")) + pause_lines(rep.get("pauses"))
    lines += fault_lines(rep.get("faults"))
    lines += recovery_lines(rep.get("recovery"))
    loop = rep["loop"]
    if loop["agents_reporting"]:
        lat, age = loop["latency_ms"], loop["data_age_ms"]
        lines += [
            f"loop ({loop['agents_reporting']} agents): rate min {_fmt(loop['rate_hz_min'], ' Hz')}"
            f" median {_fmt(loop['rate_hz_median'], ' Hz')}, deadline misses"
            f" {_fmt(loop['deadline_miss_ratio'])}",
            f"  latency p50 {_fmt(lat['p50'], ' ms')} p99 {_fmt(lat['p99'], ' ms')},"
            f" data age p50 {_fmt(age['p50'], ' ms')} p99 {_fmt(age['p99'], ' ms')}",
        ]
    else:
        lines.append("loop: no control reports in the recording")
    tot = rep["messages_total"]
    lines.append(
        f"messages: {tot['count']} on {len(rep['messages'])} topics, {tot['gaps']} missing by"
        f" sequence number, {tot['undecodable']} undecodable"
    )
    for topic, m in rep["messages"].items():
        if m["gaps"] or m["undecodable"]:
            lines.append(
                f"  {topic}: {m['count']} messages, {m['gaps']} gaps, {m['undecodable']} bad"
            )
    for w in rep["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
