"""The plant's count of the scenario's [safety] in its truth (swarm/formation/safety.py).

Judged on every truth frame of the mission (0 <= t <= duration_s), in the world NED frame whose
north/east are the scenario's x/y and whose ground is every home's: pairs of vehicles closer
than min_separation_m (every pair, not only the graph's edges), vehicles outside the geofence,
and the closest pair seen. Reported in the plant's status (`PLANT_STATUS ... "safety": {...}`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SafetyWatch"]


class SafetyWatch:
    """Counts over truth frames; `from_scenario_path` is None without a scenario [safety]."""

    def __init__(self, safety: Any, duration_s: float) -> None:
        self.limit_m = float(safety.min_separation_m)
        self.fence = safety.geofence
        self.duration_s = float(duration_s)
        self.frames = 0
        self.separation_frames = 0  # frames with at least one pair closer than the limit
        self.separation_pairs: dict[str, int] = {}  # "i-j" -> frames closer than the limit
        self.fence_frames = 0
        self.fence_vehicles: dict[str, int] = {}  # "i" -> frames outside the fence
        self.first_violation_t: float | None = None
        self.min_separation: dict[str, Any] | None = None  # {"m", "pair", "t"}

    @classmethod
    def from_scenario_path(cls, path: str | None) -> SafetyWatch | None:
        if path is None:
            return None
        from swarm.formation.scenario import load_scenario

        scenario = load_scenario(path)
        return None if scenario.safety is None else cls(scenario.safety, scenario.duration_s)

    def observe(self, t_s: float | None, pos_ned_m: np.ndarray) -> None:
        """One truth frame: t_s the mission time (None before the start), pos (n, 3) world NED."""
        if t_s is None or not 0.0 <= t_s <= self.duration_s:
            return
        self.frames += 1
        n = pos_ned_m.shape[0]
        dist = np.linalg.norm(pos_ned_m[:, None, :] - pos_ned_m[None, :, :], axis=2)
        dist[np.tril_indices(n)] = np.inf
        k = int(np.argmin(dist))
        i, j = divmod(k, n)
        if n > 1 and (self.min_separation is None or dist[i, j] < self.min_separation["m"]):
            self.min_separation = {"m": float(dist[i, j]), "pair": [i + 1, j + 1], "t": float(t_s)}
        violated = False
        if self.limit_m > 0.0:
            close = np.argwhere(dist < self.limit_m)
            for a, b in close.tolist():
                name = f"{a + 1}-{b + 1}"
                self.separation_pairs[name] = self.separation_pairs.get(name, 0) + 1
            if len(close):
                self.separation_frames += 1
                violated = True
        if self.fence is not None:
            outside = [
                v for v in range(n)
                if self.fence.problem(float(pos_ned_m[v, 0]), float(pos_ned_m[v, 1]), float(-pos_ned_m[v, 2]))
            ]
            for v in outside:
                self.fence_vehicles[str(v + 1)] = self.fence_vehicles.get(str(v + 1), 0) + 1
            if outside:
                self.fence_frames += 1
                violated = True
        if violated and self.first_violation_t is None:
            self.first_violation_t = float(t_s)

    def status(self) -> dict[str, Any]:
        return {
            "min_separation_m": self.limit_m,
            "geofence": self.fence is not None,
            "frames": self.frames,
            "separation_violation_frames": self.separation_frames,
            "separation_violation_pairs": dict(self.separation_pairs),
            "fence_violation_frames": self.fence_frames,
            "fence_violation_vehicles": dict(self.fence_vehicles),
            "first_violation_t": self.first_violation_t,
            "closest": self.min_separation,
        }
