"""The safety section of a run's report: minimum separation and [safety] violations, from the truth.

Over the mission's truth (rundata: 0 <= t, up to the stop), every pair of vehicles, not only the
graph's edges: the closest pair and when; with the recorded scenario's [safety]
(swarm/formation/safety.py), the frames and pairs closer than min_separation_m and the frames
and vehicles outside the geofence (world NED: north/east are the scenario's x/y, altitude is
above the ground of the homes). The same judgement as the plant's own count (sitl_plant/safety.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm.errors import SwarmError
from swarm.messages import DesignRecord
from swarm.recording.rundata import RunData

__all__ = ["safety_section", "safety_lines"]


def _safety_of(design: DesignRecord | None, warnings: list[str]) -> Any:
    if design is None or "safety" not in design.scenario_toml:
        return None
    from swarm.formation.scenario import parse_scenario

    try:
        return parse_scenario(design.scenario_toml).safety
    except SwarmError as exc:
        warnings.append(f"the recorded scenario's [safety] cannot be read: {exc}")
        return None


def safety_section(run: RunData) -> dict[str, Any] | None:
    """report.json's "safety" (None without truth)."""
    pos, t = run.truth_pos, run.truth_t
    if pos.shape[0] == 0 or pos.shape[1] < 2:
        return None
    n = pos.shape[1]
    iu = np.triu_indices(n, 1)
    safety = _safety_of(run.design, run.warnings)
    limit = float(safety.min_separation_m) if safety is not None else 0.0
    fence = safety.geofence if safety is not None else None
    best = (np.inf, 0, 0, 0.0)
    pairs: dict[str, int] = {}
    sep_frames = fence_frames = 0
    outside: dict[str, int] = {}
    for k in range(pos.shape[0]):
        p = pos[k]
        d = np.linalg.norm(p[iu[0]] - p[iu[1]], axis=1)
        m = int(np.argmin(d))
        if d[m] < best[0]:
            best = (float(d[m]), int(iu[0][m]) + 1, int(iu[1][m]) + 1, float(t[k]))
        if limit > 0.0 and np.any(d < limit):
            sep_frames += 1
            for a in np.flatnonzero(d < limit):
                name = f"{iu[0][a] + 1}-{iu[1][a] + 1}"
                pairs[name] = pairs.get(name, 0) + 1
        if fence is not None:
            bad = [v for v in range(n) if fence.problem(float(p[v, 0]), float(p[v, 1]), float(-p[v, 2]))]
            fence_frames += bool(bad)
            for v in bad:
                outside[str(run.ids[v])] = outside.get(str(run.ids[v]), 0) + 1
    ids = run.ids
    return {
        "min_separation_m": best[0],
        "min_separation_pair": [ids[best[1] - 1], ids[best[2] - 1]],
        "min_separation_t_s": best[3],
        "limit_m": limit if limit > 0.0 else None,
        "separation_violation_frames": sep_frames if limit > 0.0 else None,
        "separation_violation_pairs": pairs,
        "geofence": fence is not None,
        "fence_violation_frames": fence_frames if fence is not None else None,
        "fence_violation_vehicles": outside,
        "frames": int(pos.shape[0]),
    }


def safety_lines(section: dict[str, Any] | None) -> list[str]:
    if not section:
        return []
    a, b = section["min_separation_pair"]
    line = (
        f"safety: min separation {section['min_separation_m']:.3f} m (agents {a} and {b},"
        f" t = {section['min_separation_t_s']:.2f} s)"
    )
    if section["limit_m"] is not None:
        line += f", limit {section['limit_m']:g} m: {section['separation_violation_frames']} frames closer"
    if section["geofence"]:
        line += f", {section['fence_violation_frames']} frames outside the fence"
    return [line]
