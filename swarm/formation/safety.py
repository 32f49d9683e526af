"""A scenario's [safety]: the separation guard and the geofence (pure: no I/O, no clock).

    [safety]
    min_separation_m = 2.0       # no two agents closer than this (m); 0 or absent: no limit
    lookahead_s = 0.04           # an agent holds on what would break this far ahead (default:
                                 #   two control periods)
    [safety.geofence]            # every key optional, at least one
    floor_m = 5.0                # altitude above the ground (the vehicles' homes), m
    ceiling_m = 30.0
    x_m = [-20.0, 40.0]          # a box: x (north) and y (east) limits in scenario coordinates, m
    y_m = [-20.0, 40.0]
    radius_m = 60.0              # or a horizontal radius around centre_m
    centre_m = [7.5, 7.5]        #   (default: the centroid of the initial positions)

What the ground station refuses (attach_safety, when the scenario is loaded):
- the initial condition: two agents starting closer than min_separation_m (every pair), or an
  agent starting outside the fence (its start position and take-off altitude);
- the desired motion over [0, duration_s]: the designed shape under the scenario's scaling,
  phases and morphs, every pair, sampled every min(control period, 10 ms) (a rigid motion does
  not change distances, so this is exact up to the sampling); and for the fence, the designed
  shape placed on the initial condition (the best-fitting rotation and translation of the
  shape at t = 0) and flown by the sampled simulation (swarm.formation.sim) from there, which is
  where the fleet goes once converged.
The convergence from the initial condition to the shape is NOT checked (it is a transient of
the law, not the designed motion): the agents' guard covers it.

What an agent knows and does (guard_reason, called by swarm.formation.control.compute_command):
the relative positions of its neighbours in the graph (their states, extrapolated like the
law's), their stamped velocities, and its own position and altitude relative to its home
(LOCAL_POSITION_NED). The fence reaches it in its own home frame (agent_share: the ground station
shifts the box and the centre by the agent's home in the scenario). It holds when, flying the
command it is about to send while a neighbour keeps its stamped velocity or stops, that
neighbour would come closer than min_separation_m (while closing: a command that opens the
distance is always allowed, so an agent inside the limit can get out), or it would leave the
fence, within lookahead_s. Two control periods: the command is flown for one period before the
next tick can hold, and both ends of an edge may fly theirs (each checks its own command alone
over two periods, so the two together over one period stay clear, to first order; a neighbour
pushed at its stamped velocity is covered by the other prediction). Non-neighbours are not
guarded by the agents.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from swarm.errors import ScenarioError
from swarm.messages import ConfigSafety

if TYPE_CHECKING:
    from swarm.formation.scenario import Scenario

__all__ = [
    "Geofence",
    "Safety",
    "attach_safety",
    "parse_safety",
    "closest_pair",
    "fence_problem",
    "agent_share",
    "guard_reason",
    "share_problem",
    "separation_reason",
    "SAMPLE_S",
]

SAMPLE_S = 0.01  # the desired motion is checked at least this finely
LOOKAHEAD_PERIODS = 2.0


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class _Geofence(_Section):
    floor_m: float | None = None
    ceiling_m: float | None = None
    x_m: list[float] | None = None
    y_m: list[float] | None = None
    radius_m: float | None = None
    centre_m: list[float] | None = None


class _Safety(_Section):
    min_separation_m: float = 0.0
    lookahead_s: float | None = None
    geofence: _Geofence | None = None


@dataclass(frozen=True)
class Geofence:
    """The fence in scenario coordinates (x north, y east; altitude above the ground)."""

    floor_m: float | None = None
    ceiling_m: float | None = None
    x_m: tuple[float, float] | None = None
    y_m: tuple[float, float] | None = None
    centre_m: tuple[float, float] | None = None  # with radius_m
    radius_m: float | None = None

    def problem(self, x_m: float, y_m: float, altitude_m: float, axes: tuple[str, str] = ("x", "y")) -> str:
        """Which side of the fence a point is beyond ("" if inside); axes name x and y."""
        if self.floor_m is not None and altitude_m < self.floor_m:
            return f"altitude {altitude_m:.2f} m below the floor {self.floor_m:g} m"
        if self.ceiling_m is not None and altitude_m > self.ceiling_m:
            return f"altitude {altitude_m:.2f} m above the ceiling {self.ceiling_m:g} m"
        for axis, value, limits in ((axes[0], x_m, self.x_m), (axes[1], y_m, self.y_m)):
            if limits is not None and not limits[0] <= value <= limits[1]:
                side = "below" if value < limits[0] else "above"
                bound = limits[0] if value < limits[0] else limits[1]
                return f"{axis} = {value:.2f} m {side} the box's {axis} limit {bound:g} m"
        if self.radius_m is not None and self.centre_m is not None:
            r = math.hypot(x_m - self.centre_m[0], y_m - self.centre_m[1])
            if r > self.radius_m:
                return f"{r:.2f} m from the centre, beyond the radius {self.radius_m:g} m"
        return ""


@dataclass(frozen=True)
class Safety:
    """A scenario's validated [safety] (Scenario.safety)."""

    min_separation_m: float = 0.0  # 0: no limit
    lookahead_s: float = 0.0
    geofence: Geofence | None = None


def _finite(key: str, value: float) -> float:
    if not math.isfinite(value):
        raise ScenarioError(f"{key} = {value} is not a finite number")
    return float(value)


def _limits(key: str, values: list[float]) -> tuple[float, float]:
    if len(values) != 2:
        raise ScenarioError(f"{key} = {values}: give [min, max] (2 values, m), not {len(values)}")
    lo, hi = (_finite(f"{key}[{j}]", v) for j, v in enumerate(values))
    if not lo < hi:
        raise ScenarioError(f"{key} = [{lo:g}, {hi:g}]: min must be < max")
    return lo, hi


def _geofence(raw: _Geofence, start_m: np.ndarray) -> Geofence:
    key = "safety.geofence"
    given = {f for f in raw.__struct_fields__ if getattr(raw, f) is not None}
    if not given:
        raise ScenarioError(f"{key}: is empty (give floor_m, ceiling_m, x_m/y_m or radius_m)")
    floor = None if raw.floor_m is None else _finite(f"{key}.floor_m", raw.floor_m)
    ceiling = None if raw.ceiling_m is None else _finite(f"{key}.ceiling_m", raw.ceiling_m)
    if floor is not None and ceiling is not None and not floor < ceiling:
        raise ScenarioError(f"{key}.floor_m = {floor:g} must be below {key}.ceiling_m = {ceiling:g}")
    if raw.radius_m is not None and (raw.x_m is not None or raw.y_m is not None):
        raise ScenarioError(f"{key}: give a box (x_m, y_m) or a radius (radius_m), not both")
    if raw.centre_m is not None and raw.radius_m is None:
        raise ScenarioError(f"{key}.centre_m: only with radius_m")
    radius = centre = None
    if raw.radius_m is not None:
        radius = _finite(f"{key}.radius_m", raw.radius_m)
        if radius <= 0.0:
            raise ScenarioError(f"{key}.radius_m = {radius:g} must be > 0")
        if raw.centre_m is None:
            c = start_m[:, :2].mean(axis=0)
            centre = (float(c[0]), float(c[1]))
        else:
            centre = _point(f"{key}.centre_m", raw.centre_m)
    return Geofence(
        floor_m=floor, ceiling_m=ceiling,
        x_m=None if raw.x_m is None else _limits(f"{key}.x_m", raw.x_m),
        y_m=None if raw.y_m is None else _limits(f"{key}.y_m", raw.y_m),
        centre_m=centre, radius_m=radius,
    )


def _point(key: str, values: list[float]) -> tuple[float, float]:
    if len(values) != 2:
        raise ScenarioError(f"{key} = {values}: give [x, y] (2 values, m), not {len(values)}")
    return _finite(f"{key}[0]", values[0]), _finite(f"{key}[1]", values[1])


def parse_safety(raw: dict[str, Any], scenario: Scenario) -> Safety:
    """The [safety] table, validated (errors name the key and the value)."""
    from swarm.formation.scenario import _decode_error

    try:
        section = msgspec.convert(raw, _Safety)
    except msgspec.ValidationError as exc:
        raise _decode_error(exc, prefix=".safety") from None
    limit = _finite("safety.min_separation_m", section.min_separation_m)
    if limit < 0.0:
        raise ScenarioError(f"safety.min_separation_m = {limit:g} must be >= 0 (0: no limit)")
    period = 1.0 / scenario.rate_hz
    if section.lookahead_s is None:
        lookahead = LOOKAHEAD_PERIODS * period
    else:
        lookahead = _finite("safety.lookahead_s", section.lookahead_s)
        if not period <= lookahead <= 10.0:
            raise ScenarioError(
                f"safety.lookahead_s = {lookahead:g} must be in [{period:g}, 10] s (at least one"
                " control period: the command is flown that long before the next tick can hold)"
            )
    fence = None if section.geofence is None else _geofence(section.geofence, scenario.initial_positions_m)
    return Safety(min_separation_m=limit, lookahead_s=lookahead, geofence=fence)


# --- the checks before take-off ---------------------------------------------------------------


def closest_pair(points_m: np.ndarray) -> tuple[float, int, int]:
    """(distance, i, j) of the closest pair of points (n, m), 0-based, i < j."""
    diff = points_m[:, None, :] - points_m[None, :, :]
    dist = np.linalg.norm(diff, axis=2)
    dist[np.tril_indices(len(points_m))] = np.inf
    flat = int(np.argmin(dist))
    i, j = divmod(flat, len(points_m))
    return float(dist[i, j]), i, j


def _altitudes_m(scenario: Scenario, points_m: np.ndarray) -> np.ndarray:
    """Altitude above the ground of points in scenario coordinates (..., m)."""
    if points_m.shape[-1] == 3:
        return scenario.altitude_m + points_m[..., 2]
    return np.full(points_m.shape[:-1], scenario.altitude_m)


def fence_problem(fence: Geofence, scenario: Scenario, points_m: np.ndarray) -> tuple[int, str]:
    """(0-based agent, why) of the first point (n, m) outside the fence, or (-1, "")."""
    alt = _altitudes_m(scenario, points_m)
    for i, p in enumerate(points_m):
        why = fence.problem(float(p[0]), float(p[1]), float(alt[i]))
        if why:
            return i, why
    return -1, ""


def _sample_times(scenario: Scenario) -> np.ndarray:
    step = min(1.0 / scenario.rate_hz, SAMPLE_S)
    count = int(math.ceil(scenario.duration_s / step - 1e-9))
    return np.minimum(np.arange(count + 1) * step, scenario.duration_s)


def _check_separation(scenario: Scenario, limit_m: float) -> None:
    from swarm.formation.phases import mission_phases, phase_index_at

    key = f"safety.min_separation_m = {limit_m:g}"
    d, i, j = closest_pair(scenario.initial_positions_m)
    if d < limit_m:
        raise ScenarioError(f"{key}: agents {i + 1} and {j + 1} start {d:.3g} m apart (initial)")
    phases = mission_phases(scenario)
    pairs = [closest_pair(p.positions_m) for p in phases]  # at scale 1: a scaled shape keeps its closest pair
    for t in _sample_times(scenario):
        k = phase_index_at(phases, float(t))
        ph = phases[k]
        if ph.from_positions_m is not None and t < ph.morph_end_s:
            d, i, j = closest_pair(ph.shape_at(float(t)))
        else:
            d = pairs[k][0] * ph.scale_at(float(t))
            i, j = pairs[k][1], pairs[k][2]
        if d < limit_m:
            raise ScenarioError(
                f"{key}: the desired motion brings agents {i + 1} and {j + 1} to {d:.3g} m at"
                f" t = {t:.3f} s"
            )


def _placed_shape(scenario: Scenario) -> np.ndarray:
    """The desired shape at t = 0 on the initial condition: best-fitting rotation and translation."""
    from swarm.formation.phases import desired_positions_m, mission_phases

    shape = desired_positions_m(mission_phases(scenario), 0.0)
    start = scenario.initial_positions_m
    a, b = shape - shape.mean(axis=0), start - start.mean(axis=0)
    u, _s, vt = np.linalg.svd(a.T @ b)
    sign = np.ones(a.shape[1])
    sign[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = (u * sign) @ vt  # a @ rotation best matches b (a proper rotation)
    return a @ rotation + start.mean(axis=0)


def _check_fence(scenario: Scenario, fence: Geofence) -> None:
    from swarm.formation.sim import simulate

    i, why = fence_problem(fence, scenario, scenario.initial_positions_m)
    if i >= 0:
        raise ScenarioError(f"safety.geofence: agent {i + 1} starts outside the fence: {why} (initial)")
    desired = dataclasses.replace(scenario, initial_positions_m=_placed_shape(scenario))
    sim = simulate(desired, "sampled", sample_hz=min(scenario.rate_hz, 1.0 / SAMPLE_S))
    for t, points in zip(sim.times_s, sim.positions_m, strict=True):
        i, why = fence_problem(fence, scenario, points)
        if i >= 0:
            raise ScenarioError(
                f"safety.geofence: the desired motion takes agent {i + 1} outside the fence at"
                f" t = {t:.3f} s: {why}"
            )


def attach_safety(scenario: Scenario, raw: dict[str, Any]) -> Scenario:
    """The scenario with its [safety] validated and checked (see the module's docstring)."""
    safety = parse_safety(raw, scenario)
    if safety.min_separation_m > 0.0:
        _check_separation(scenario, safety.min_separation_m)
    if safety.geofence is not None:
        _check_fence(scenario, safety.geofence)
    return dataclasses.replace(scenario, safety=safety)


# --- an agent's share, and its guard ---------------------------------------------------------


def agent_share(safety: Safety | None, home_m: np.ndarray) -> ConfigSafety | None:
    """The ConfigSafety of the agent whose home is at home_m (scenario x, y), in its home frame."""
    if safety is None or (safety.min_separation_m <= 0.0 and safety.geofence is None):
        return None
    f = safety.geofence or Geofence()
    hx, hy = float(home_m[0]), float(home_m[1])
    return ConfigSafety(
        min_separation_m=safety.min_separation_m,
        lookahead_s=safety.lookahead_s,
        floor_m=f.floor_m,
        ceiling_m=f.ceiling_m,
        north_m=[f.x_m[0] - hx, f.x_m[1] - hx] if f.x_m is not None else [],
        east_m=[f.y_m[0] - hy, f.y_m[1] - hy] if f.y_m is not None else [],
        centre_ned_m=[f.centre_m[0] - hx, f.centre_m[1] - hy] if f.centre_m is not None else [],
        radius_m=f.radius_m,
    )


def _config_fence(share: ConfigSafety) -> Geofence:
    return Geofence(
        floor_m=share.floor_m, ceiling_m=share.ceiling_m,
        x_m=(share.north_m[0], share.north_m[1]) if len(share.north_m) == 2 else None,
        y_m=(share.east_m[0], share.east_m[1]) if len(share.east_m) == 2 else None,
        centre_m=(share.centre_ned_m[0], share.centre_ned_m[1]) if len(share.centre_ned_m) == 2 else None,
        radius_m=share.radius_m,
    )


def share_problem(share: ConfigSafety) -> str:
    """Why an agent must refuse its ConfigSafety ("" if it is acceptable)."""
    values = [share.min_separation_m, share.lookahead_s, *share.north_m, *share.east_m, *share.centre_ned_m]
    values += [v for v in (share.floor_m, share.ceiling_m, share.radius_m) if v is not None]
    if not all(math.isfinite(v) for v in values):
        return "a non-finite number"
    for name in ("north_m", "east_m"):
        limits = getattr(share, name)
        if limits and (len(limits) != 2 or not limits[0] < limits[1]):
            return f"{name} = {limits}: give [min, max] with min < max, or []"
    if (len(share.centre_ned_m) == 2) != (share.radius_m is not None) or len(share.centre_ned_m) not in (0, 2):
        return "centre_ned_m ([north, east]) and radius_m go together"
    if share.floor_m is not None and share.ceiling_m is not None and not share.floor_m < share.ceiling_m:
        return f"floor_m = {share.floor_m:g} must be below ceiling_m = {share.ceiling_m:g}"
    if share.min_separation_m > 0.0 and share.lookahead_s <= 0.0:
        return "lookahead_s must be > 0 with a min_separation_m"
    return ""


def _closest_ahead(z: np.ndarray, w: np.ndarray, horizon_s: float) -> tuple[float, float]:
    """(distance, tau) of the closest approach of z + w tau over tau in [0, horizon_s]."""
    ww = float(w @ w)
    tau = 0.0 if ww <= 0.0 else min(max(-float(z @ w) / ww, 0.0), horizon_s)
    return float(np.linalg.norm(z + w * tau)), tau


def separation_reason(
    limit_m: float,
    lookahead_s: float,
    neighbour: int,
    z_ned_m: np.ndarray,
    command_ned_m_s: np.ndarray,
    neighbour_velocity_ned_m_s: np.ndarray,
) -> str:
    """Why to hold for this neighbour ("" if not). z = p_own - p_neighbour at the control
    instant. Two predictions over [0, lookahead_s] with the own command: the neighbour keeps its
    stamped velocity, or it stops (it may hold this very tick). Hold when either brings the pair
    closer than the limit while closing; a command that opens the distance is always allowed,
    so an agent already inside the limit can move out."""
    now = float(np.linalg.norm(z_ned_m))
    worst, when = math.inf, 0.0
    for w in (command_ned_m_s - neighbour_velocity_ned_m_s, command_ned_m_s):
        ahead, tau = _closest_ahead(z_ned_m, w, lookahead_s)
        if tau > 0.0 and ahead < worst:
            worst, when = ahead, tau
    if worst < limit_m:
        return (
            f"separation: neighbour {neighbour} at {now:.2f} m, {worst:.2f} m in {when:.2g} s"
            f" (limit {limit_m:g} m)"
        )
    return ""


def guard_reason(
    share: ConfigSafety | None,
    relative: list[tuple[int, np.ndarray, np.ndarray]],
    position_local_ned_m: list[float],
    command_ned_m_s: np.ndarray,
) -> str:
    """Why the agent must hold ("" if it need not).

    relative: (neighbour, z = p_own - p_neighbour, the neighbour's velocity), NED, at the
    control instant; position_local_ned_m: the own position from home at that instant
    ([] if unknown: the fence cannot be judged, and says so); command_ned_m_s: the command about
    to be flown (NED)."""
    if share is None:
        return ""
    reasons = []
    if share.min_separation_m > 0.0:
        for other, z, v in relative:
            why = separation_reason(share.min_separation_m, share.lookahead_s, other, z, command_ned_m_s, v)
            if why:
                reasons.append(why)
    fence = _config_fence(share)
    if fence != Geofence():
        if len(position_local_ned_m) != 3:
            reasons.append("geofence: no local position to judge it by")
        else:
            p = np.asarray(position_local_ned_m, dtype=float)
            for tau, where in ((0.0, ""), (share.lookahead_s, f" in {share.lookahead_s:.3g} s")):
                q = p + command_ned_m_s * tau  # the fence is convex: the two ends decide
                why = fence.problem(float(q[0]), float(q[1]), float(-q[2]), ("north", "east"))
                if why:
                    reasons.append(f"geofence: {why}{where}")
                    break
    return "; ".join(reasons)
