"""Where the plant's vehicles start: explicit positions, a scenario's [initial] table, or a grid."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from swarm.errors import ScenarioError, VehicleError

__all__ = ["grid_positions", "initial_conditions", "scenario_agent_count"]


def grid_positions(n: int, spacing_m: float) -> np.ndarray:
    """Ground positions (n, e, 0) on a square grid, row by row (north), spaced spacing_m."""
    cols = math.ceil(math.sqrt(n))
    idx = np.arange(n)
    return np.stack([(idx // cols) * spacing_m, (idx % cols) * spacing_m, np.zeros(n)], axis=1)


def initial_conditions(cfg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(ground positions (n, 3) world NED, headings (n,) rad) of a PlantOptions: explicit, scenario, or grid."""
    rng = np.random.default_rng(cfg.seed)
    if cfg.ground_ned_m is not None:
        ground = np.asarray(cfg.ground_ned_m, dtype=float).reshape(-1, 3)
        if ground.shape[0] != cfg.vehicles:
            raise VehicleError(f"{ground.shape[0]} initial positions for {cfg.vehicles} vehicles")
    elif cfg.scenario is not None:
        ground, headings = _scenario_initial(cfg.scenario, cfg.vehicles)
        if cfg.headings_rad is None:
            return ground, headings
    else:
        ground = grid_positions(cfg.vehicles, cfg.grid_spacing_m)
    if cfg.headings_rad is not None:
        headings = np.asarray(cfg.headings_rad, dtype=float)
        if headings.shape != (cfg.vehicles,):
            raise VehicleError(f"{headings.size} initial headings for {cfg.vehicles} vehicles")
    else:
        headings = rng.uniform(-math.pi, math.pi, cfg.vehicles)
    return ground, headings


def scenario_agent_count(path: str) -> int:
    return _scenario_initial(path, None)[0].shape[0]


def _scenario_initial(path: str, vehicles: int | None) -> tuple[np.ndarray, np.ndarray]:
    try:
        from swarm.formation import scenario as scenario_mod
    except ImportError as exc:
        raise ScenarioError(f"--scenario {path}: swarm.formation.scenario is not available ({exc})") from None
    scn = scenario_mod.load_scenario(path)
    ic = scenario_mod.initial_conditions(scn)
    if isinstance(ic, tuple):
        positions, headings = ic[0], ic[1]
    else:
        positions = getattr(ic, "positions", None)
        if positions is None:
            positions = ic.positions_m
        headings = getattr(ic, "headings_rad", None)
        if headings is None:
            headings = ic.headings
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ScenarioError(f"--scenario {path}: initial positions have shape {pos.shape}")
    if pos.shape[1] == 2:
        pos = np.hstack([pos, np.zeros((pos.shape[0], 1))])
    pos[:, 2] = 0.0  # vehicles start landed: the [initial] table gives the ground position
    if vehicles is not None and pos.shape[0] != vehicles:
        raise ScenarioError(
            f"--scenario {path} has {pos.shape[0]} agents but --vehicles is {vehicles}"
        )
    return pos, np.asarray(headings, dtype=float).reshape(pos.shape[0])
