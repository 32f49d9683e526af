"""The phases of a run in its report (from the truth and the control reports).

A phased mission's design record carries its scenario text with every [[phases]] entry (the
phases uploaded in flight too: the newest record is the mission). From it:
- desired distances of any pair at every truth sample (the desired shape of the instant:
  scaled, morphing), which the report's whole-run formation metrics use;
- per phase: the steady-state max |e| over the last half of the phase (its own edges; after
  its morph if the morph runs longer than the first half), the max
  |e| during its morph, at its switch (+-0.5 s), the centroid speed and rotation rate measured
  over the last half against the phase's design, and on which control tick every agent switched.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm.errors import SwarmError
from swarm.messages import DesignRecord
from swarm.recording.rundata import RunData

__all__ = ["mission_of", "desired_for_pairs", "phase_section", "phase_lines", "SWITCH_WINDOW_S"]

SWITCH_WINDOW_S = 0.5


def mission_of(design: DesignRecord | None, warnings: list[str] | None = None) -> Any:
    """The recorded mission as a Scenario when it has phases (else None)."""
    if design is None or "phases" not in design.scenario_toml:
        return None
    from swarm.formation.scenario import parse_scenario

    try:
        scenario = parse_scenario(design.scenario_toml)
    except SwarmError as exc:
        if warnings is not None:
            warnings.append(f"the recorded mission's phases cannot be read: {exc}")
        return None
    return scenario if scenario.phases else None


def desired_for_pairs(scenario: Any, tails: np.ndarray, heads: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """|p*_tail(t) - p*_head(t)| (T, E) of 0-based agent pairs over mission times t_s."""
    from swarm.formation.phases import desired_distances_m

    return desired_distances_m(scenario, np.stack([tails, heads], axis=1), t_s)


def _rotation_rate(z: np.ndarray, t: np.ndarray, dims: int) -> float | None:
    from swarm.recording.report import _rotation_steps

    if t.size < 2:
        return None
    steps = _rotation_steps(z, dims)
    span = float(t[-1] - t[0])
    if span <= 0:
        return None
    total = np.sum(steps, axis=0) / span
    return float(total) if dims == 2 else float(np.linalg.norm(total))


def _rel(measured: float | None, design: float) -> float | None:
    if measured is None:
        return None
    return abs(measured - design) / abs(design) if design else abs(measured - design)


def phase_section(run: RunData, scenario: Any) -> dict[str, Any]:
    """report.json "phases": per phase metrics and the switch ticks."""
    from swarm.formation.phases import mission_phases

    phases = mission_phases(scenario)
    index = {ident: i for i, ident in enumerate(run.ids)}
    t = run.truth_t
    dims = scenario.dims
    centroid = run.truth_pos.mean(axis=1) if t.size else np.zeros((0, 3))
    t_end = float(t[-1]) if t.size else 0.0
    rows = []
    for k, ph in enumerate(phases):
        end = phases[k + 1].at_s if k + 1 < len(phases) else t_end
        pairs = [(int(a), int(b)) for a, b in ph.edges.tolist()]
        tails = np.array([index.get(a + 1, -1) for a, _ in pairs])
        heads = np.array([index.get(b + 1, -1) for _, b in pairs])
        row: dict[str, Any] = {
            "phase": ph.index, "name": ph.name, "at_s": ph.at_s, "end_s": end,
            "morph_s": ph.morph_s, "changes": list(ph.changes),
        }
        rows.append(row)
        if not t.size or np.any(tails < 0) or np.any(heads < 0):
            continue
        inside = (t >= ph.at_s) & (t < end)
        half = max(ph.at_s + (end - ph.at_s) / 2.0, ph.morph_end_s)  # the last half, after any morph
        steady = inside & (t >= half)
        z = run.truth_pos[:, tails, :] - run.truth_pos[:, heads, :]
        lengths = np.linalg.norm(z, axis=2)
        desired = desired_for_pairs(scenario, ph.edges[:, 0], ph.edges[:, 1], t)
        abs_e = np.abs(lengths - desired)
        near = np.abs(t - ph.at_s) <= SWITCH_WINDOW_S
        morph = (t >= ph.at_s) & (t <= ph.morph_end_s) if ph.morph_s > 0 else np.zeros_like(inside)
        w = ph.angular_velocity_rad_s
        w_design = float(w) if dims == 2 else float(np.linalg.norm(w))
        if not scenario.compensate_rotation and steady.any():
            scales = np.array([ph.scale_at(float(x)) if x >= ph.morph_end_s else 1.0 for x in t[steady]])
            w_design = float(np.mean(w_design / scales))
        v_design = float(np.linalg.norm(ph.velocity_m_s))
        speed = None
        if steady.sum() > 1:
            dt = np.diff(t[steady])
            vel = np.diff(centroid[steady], axis=0) / dt[:, None]
            speed = float(np.linalg.norm(vel, axis=1).mean())
        rate = _rotation_rate(z[steady], t[steady], dims) if steady.sum() > 1 else None
        row.update({
            "steady_state_from_s": half,
            "steady_state_max_abs_error_m": float(abs_e[steady].max()) if steady.any() else None,
            "max_abs_error_m": float(abs_e[inside].max()) if inside.any() else None,
            "morph_max_abs_error_m": float(abs_e[morph].max()) if morph.any() else None,
            "switch_max_abs_error_m": float(abs_e[near].max()) if (near.any() and k) else None,
            "angular_velocity_rad_s": {"design": w_design, "measured": rate,
                                       "relative_error": _rel(rate, w_design)},
            "centroid_speed_m_s": {"design": v_design, "measured": speed,
                                   "relative_error": _rel(speed, v_design)},
        })
    switches = []
    period_ns = round(1e9 / scenario.rate_hz)
    t0 = run.t0_ns
    for ph in phases[1:]:
        firsts = {aid: ticks[ph.index] for aid, ticks in run.phase_ticks.items() if ph.index in ticks}
        # The tick of the mission grid t0 + k T (a real-time tick runs a little after its instant).
        grid = {a: (ns - t0) // period_ns for a, ns in firsts.items()} if t0 is not None else {}
        switches.append({
            "phase": ph.index, "at_s": ph.at_s,
            "first_tick_t_s": {str(a): (ns - t0) / 1e9 if t0 is not None else None for a, ns in sorted(firsts.items())},
            "first_tick_grid": {str(a): int(k) for a, k in sorted(grid.items())},
            "agents": len(firsts),
            "same_tick": (len(grid) == len(scenario.positions_m) and len(set(grid.values())) == 1)
            if run.phase_ticks else None,
        })
    return {"phases": rows, "switches": switches}


def _f(x: Any, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def phase_lines(section: dict[str, Any]) -> list[str]:
    lines = ["phases (truth):"]
    for p in section["phases"]:
        w, v = p.get("angular_velocity_rad_s", {}), p.get("centroid_speed_m_s", {})
        extra = f", morph max |e| {_f(p.get('morph_max_abs_error_m'))} m" if p["morph_s"] else ""
        extra += f", at the switch {_f(p.get('switch_max_abs_error_m'))} m" if p["phase"] else ""
        lines.append(
            f"  {p['phase']} {p['name']} [{p['at_s']:g}, {p['end_s']:g}) s: steady max |e|"
            f" {_f(p.get('steady_state_max_abs_error_m'))} m{extra}; rate {_f(w.get('measured'))}"
            f" rad/s (design {_f(w.get('design'))}); speed {_f(v.get('measured'))} m/s"
            f" (design {_f(v.get('design'))})"
        )
    for s in section["switches"]:
        ticks = sorted(set(s["first_tick_grid"].values()))
        if s["same_tick"] is None:
            lines.append(f"  switch to phase {s['phase']} at {s['at_s']:g} s: no control reports")
            continue
        lines.append(
            f"  switch to phase {s['phase']} at {s['at_s']:g} s: {s['agents']} agents,"
            f" first tick (mission grid) {ticks} -> {'same tick' if s['same_tick'] else 'NOT the same tick'}"
        )
    return lines
