"""Missions in phases: a scenario's [[phases]], validated and designed before take-off (pure).

    [[phases]]
    at_s = 10.0                  # mission time of the switch (on the control grid)
    morph_s = 5.0                # only with [phases.formation]: the shape moves over this long
    [phases.motion]              # a new motion (both keys; a missing one is 0); none = kept
    velocity = [0.5, 0.0]
    angular_velocity = 0.0
    [phases.scaling]             # a new s(t), from the switch (after a morph: from its end),
    kind = "sine"                #   continuing from the scale at the switch: S(t) = K (1 + s)
    amplitude = 0.1              #   with K = S_before / (1 + s(0)); none = kept
    omega = 1.0
    [phases.formation]           # a new shape for the same agents (a morph)
    positions = [[0, 0], [15, 0], [22, 12], [7, 12]]
    edges = [[1, 2], ...]        # optional (default: the previous phase's)
    gain = 5.0                   # optional (default: the previous phase's)

Semantics (docs/phases.md): everything a phase does not give is carried over. Motion vectors are
in the formation's body frame, whose axes are those of the scenario coordinates. A new shape is
placed on the current one by its centroid (its axes are the body frame's); the morph moves the
desired shape from the one held at the switch, A = S(at_s) P_before, to the new one B (scale 1)
along p*(t) = (1 - h) A + h B with h the smoothstep of (t - at_s) / morph_s, with the motion of
the phase going on and the feed-forward of the morph (swarm/formation/phase_law.py). After the
morph the scale is 1, or the phase's [scaling] from the morph's end.

Checked here for every phase, before anything flies: the keys and values (errors name
`phases[i].key`), the switch on the control grid, each shape rigid with enough incident
directions per agent, every intermediate shape of a morph too (sampled), the scaling well posed
on the phase's interval, and the sampled-loop stability bound T c lambda_max < 1.8 of each phase
(and along each morph).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from swarm.errors import DesignError, RigidityError, ScalingError, ScenarioError
from swarm.formation import scaling as scaling_signals
from swarm.formation.design import Design, design_formation, design_parameters
from swarm.formation.rigidity import check_rigidity
from swarm.messages import ScalingNone, ScalingSpec

if TYPE_CHECKING:
    from swarm.formation.scenario import Scenario

__all__ = [
    "Phase",
    "MORPH_SAMPLES",
    "mission_phases",
    "attach_phases",
    "phase_index_at",
    "desired_positions_m",
    "desired_distances_m",
    "phased_controller",
    "design_phases",
    "parse_phase_file",
    "phase_toml",
]

MORPH_SAMPLES = 41  # intermediate shapes checked along a morph (h = 0, 1/40, ..., 1)


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class _Motion(_Section):
    velocity: list[float] | None = None
    angular_velocity: float | list[float] | None = None


class _Formation(_Section):
    positions: list[list[float]]
    edges: list[tuple[int, int]] | None = None
    gain: float | None = None


class _PhaseFile(_Section):
    at_s: float
    morph_s: float = 0.0
    name: str = ""
    motion: _Motion | None = None
    scaling: dict[str, Any] | None = None
    formation: _Formation | None = None


@dataclass(frozen=True)
class Phase:
    """One phase of a mission (index 0: the scenario's base, from t = 0). Positions in scenario
    coordinates (the body frame), m; positions_m is the shape at scale 1 after any morph."""

    index: int
    at_s: float
    morph_s: float
    positions_m: np.ndarray  # (n, m)
    edges: np.ndarray  # (E, 2) 0-based
    gain: float
    velocity_m_s: np.ndarray  # (m,)
    angular_velocity_rad_s: float | np.ndarray
    scaling: ScalingSpec
    scaling_origin_s: float = 0.0
    scale_base: float = 1.0
    from_positions_m: np.ndarray | None = None  # a morph: the shape held at the switch (scaled)
    loop_gain: float = 0.0
    name: str = ""
    changes: tuple[str, ...] = ()  # "motion", "scaling", "formation"

    @property
    def morph_end_s(self) -> float:
        return self.at_s + self.morph_s

    def scale_at(self, t_s: float) -> float:
        """S(t) after the morph: scale_base * (1 + s(t - scaling_origin_s))."""
        return self.scale_base * float(scaling_signals.scale_of_t(self.scaling, t_s - self.scaling_origin_s))

    def scale_rate_at(self, t_s: float) -> float:
        return self.scale_base * float(scaling_signals.ds_of_t(self.scaling, t_s - self.scaling_origin_s))

    def shape_at(self, t_s: float) -> np.ndarray:
        """The desired shape (scaled) at mission time t_s inside this phase."""
        if self.from_positions_m is not None and t_s < self.morph_end_s:
            tau = min(max((t_s - self.at_s) / self.morph_s, 0.0), 1.0)
            h = tau * tau * (3.0 - 2.0 * tau)
            return (1.0 - h) * self.from_positions_m + h * self.positions_m
        return self.scale_at(t_s) * self.positions_m

    @property
    def desired_distances_m(self) -> np.ndarray:
        z = self.positions_m[self.edges[:, 0]] - self.positions_m[self.edges[:, 1]]
        return np.linalg.norm(z, axis=1)


def _base(scenario: Scenario) -> Phase:
    m = scenario.dims
    v = scenario.velocity_m_s if scenario.velocity_m_s is not None else np.zeros(m)
    w = scenario.angular_velocity_rad_s
    if w is None:
        w = 0.0 if m == 2 else np.zeros(3)
    return Phase(
        index=0, at_s=0.0, morph_s=0.0, positions_m=scenario.positions_m, edges=scenario.edges,
        gain=scenario.gain, velocity_m_s=np.asarray(v, dtype=float), angular_velocity_rad_s=w,
        scaling=scenario.scaling, loop_gain=scenario.loop_gain, name="base",
    )


def mission_phases(scenario: Scenario) -> list[Phase]:
    """[the base phase, *scenario.phases]."""
    return [_base(scenario), *getattr(scenario, "phases", ())]


def phase_index_at(phases: list[Phase], t_s: float) -> int:
    """Index (into `phases`) of the phase flying at mission time t_s."""
    k = 0
    for i, p in enumerate(phases):
        if t_s >= p.at_s:
            k = i
    return k


def desired_positions_m(phases: list[Phase], t_s: float) -> np.ndarray:
    """The desired (scaled, morphing) shape at mission time t_s, (n, m)."""
    return phases[phase_index_at(phases, t_s)].shape_at(t_s)


def desired_distances_m(scenario: Scenario, edges: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """|p*_tail(t) - p*_head(t)| of the given pairs (E, 2) in the desired shape of each instant, (T, E)."""
    phases = mission_phases(scenario)
    out = np.empty((len(times_s), len(edges)))
    for row, t in enumerate(np.asarray(times_s, dtype=float)):
        shape = desired_positions_m(phases, float(t))
        out[row] = np.linalg.norm(shape[edges[:, 0]] - shape[edges[:, 1]], axis=1)
    return out


def phased_controller(
    scenario: Scenario, design: Design, lead_s: float = 0.0
) -> Callable[[float, np.ndarray], np.ndarray]:
    """u(t, p) of the whole formation for the one-process simulator, with the morph's per-agent
    feed-forward as the agents compute it. t is the law's instant; the phase is the tick's,
    t - lead_s (the sampled simulator's hold lead), as the agents decide it."""
    from swarm.formation import law
    from swarm.formation.design import rigid_motion_velocities, solve_per_agent

    phases = mission_phases(scenario)
    designs = design_phases(scenario, design)
    comp = scenario.compensate_rotation

    def velocities(t_s: float, p: np.ndarray) -> np.ndarray:
        k = phase_index_at(phases, t_s - lead_s + 1e-9)
        ph, dz = phases[k], designs[k]
        if ph.from_positions_m is not None and t_s < ph.morph_end_s:
            tau = min(max((t_s - ph.at_s) / ph.morph_s, 0.0), 1.0)
            h, dh = tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau) / ph.morph_s
            shape = (1.0 - h) * ph.from_positions_m + h * ph.positions_m
            u_star = rigid_motion_velocities(shape, ph.velocity_m_s, ph.angular_velocity_rad_s)
            u_star = u_star + dh * (ph.positions_m - ph.from_positions_m)
            x = solve_per_agent(shape, ph.edges, u_star)
            d = np.linalg.norm(shape[ph.edges[:, 0]] - shape[ph.edges[:, 1]], axis=1)
            return law.formation_velocities(p, ph.edges, d, x.mu, x.mu_tilde, ph.gain)
        if k == 0:
            scale = float(scaling_signals.scale_of_t(ph.scaling, t_s))
            mu, mu_tilde = dz.mu_at(ph.scaling, t_s, comp)
        else:
            scale, ds = ph.scale_at(t_s), ph.scale_rate_at(t_s)
            f = scale if comp else 1.0
            mu = law.mu_at(dz.translation.mu, dz.rotation.mu, dz.scaling.mu, ds, f)
            mu_tilde = law.mu_at(dz.translation.mu_tilde, dz.rotation.mu_tilde, dz.scaling.mu_tilde, ds, f)
        return law.formation_velocities(p, ph.edges, scale * ph.desired_distances_m, mu, mu_tilde, ph.gain)

    return velocities


# --- validation -----------------------------------------------------------------------------


def _shape_problem(key: str, shape: np.ndarray, edges: np.ndarray, where: str = "") -> None:
    report = check_rigidity(shape, edges)
    if not report.ok:
        raise RigidityError(f"{key}: the shape{where} is not rigid: " + "; ".join(report.problems))


def _loop_gain(key: str, shape: np.ndarray, edges: np.ndarray, gain: float, rate_hz: float) -> float:
    from swarm.formation.scenario import LOOP_GAIN_LIMIT, fastest_mode

    lam = fastest_mode(shape, edges)
    a = gain * lam / rate_hz
    if a >= LOOP_GAIN_LIMIT:
        raise ScenarioError(
            f"{key}: agents.rate_hz = {rate_hz:g} is too slow for gain {gain:g} on this shape"
            f" (T c lambda_max = {a:.2f}, unstable at 2; lambda_max {lam:.3g})"
        )
    return a


def _motion(key: str, motion: _Motion, m: int) -> tuple[np.ndarray, float | np.ndarray]:
    from swarm.formation.scenario import _finite, _vector

    v = np.zeros(m) if motion.velocity is None else _vector(f"{key}.velocity", motion.velocity, m, f"a {m}D velocity, m/s")
    w = motion.angular_velocity
    if m == 2:
        if isinstance(w, list):
            raise ScenarioError(f"{key}.angular_velocity: in 2D it is one number (rad/s)")
        return v, 0.0 if w is None else _finite(f"{key}.angular_velocity", w)
    if w is not None and not isinstance(w, list):
        raise ScenarioError(f"{key}.angular_velocity: in 3D it is a vector [wx, wy, wz] (rad/s)")
    return v, np.zeros(3) if w is None else _vector(f"{key}.angular_velocity", w, 3, "[wx, wy, wz], rad/s")


def _signal(key: str, table: dict[str, Any], horizon_s: float) -> ScalingSpec:
    from swarm.formation.scenario import _decode_error

    if "compensate_rotation" in table:
        raise ScenarioError(f"{key}.compensate_rotation: set it once, in the scenario's [scaling]")
    if not table:
        return ScalingNone()
    try:
        spec = msgspec.convert(table, ScalingSpec)
    except msgspec.ValidationError as exc:
        raise _decode_error(exc, prefix=f".{key}") from None
    try:
        scaling_signals.validate(spec, max(horizon_s, 0.0))
    except ScalingError as exc:
        raise ScalingError(f"{key}: {exc}") from None
    return spec


def _edges(key: str, ids: list[tuple[int, int]], positions: np.ndarray) -> np.ndarray:
    from swarm.formation.scenario import _validate_edges

    try:
        return _validate_edges(ids, positions.shape[0], positions)
    except ScenarioError as exc:
        raise ScenarioError(str(exc).replace("formation.edges", f"{key}.edges", 1)) from None


def _check_morph(key: str, a: np.ndarray, b: np.ndarray, edges: np.ndarray, gain: float, rate_hz: float, p: _PhaseFile) -> float:
    """Every intermediate shape of the morph rigid, non-degenerate and sampled-stable."""
    worst = 0.0
    for tau in np.linspace(0.0, 1.0, MORPH_SAMPLES):
        h = tau * tau * (3.0 - 2.0 * tau)
        shape = (1.0 - h) * a + h * b
        where = "" if tau == 1.0 else f" of the morph at t = {p.at_s + tau * p.morph_s:.3f} s (h = {h:.3f})"
        _shape_problem(f"{key}.formation", shape, edges, where)
        worst = max(worst, _loop_gain(f"{key}.formation", shape, edges, gain, rate_hz))
    return worst


def attach_phases(scenario: Scenario, raw: list[dict[str, Any]]) -> Scenario:
    """The scenario with its [[phases]] validated (ScenarioError and subclasses name the key)."""
    from swarm.formation.scenario import _decode_error, _finite, _matrix, _positive

    entries = []
    for i, table in enumerate(raw):
        try:
            entries.append(msgspec.convert(table, _PhaseFile))
        except msgspec.ValidationError as exc:
            raise _decode_error(exc, prefix=f".phases[{i}]") from None
    n, m = scenario.positions_m.shape
    period = 1.0 / scenario.rate_hz
    phases = [_base(dataclasses.replace(scenario, velocity_m_s=None, angular_velocity_rad_s=None))]
    base_design = design_formation(scenario)
    phases[0] = dataclasses.replace(
        phases[0], velocity_m_s=np.asarray(base_design.velocity_m_s, dtype=float),
        angular_velocity_rad_s=base_design.angular_velocity_rad_s,
    )
    for i, p in enumerate(entries):
        key = f"phases[{i}]"
        prev = phases[-1]
        at = _finite(f"{key}.at_s", p.at_s)
        morph = _finite(f"{key}.morph_s", p.morph_s)
        if not prev.at_s < at < scenario.duration_s:
            raise ScenarioError(
                f"{key}.at_s = {at:g}: must lie after the previous switch ({prev.at_s:g} s) and"
                f" before duration_s ({scenario.duration_s:g} s)"
            )
        if at < prev.morph_end_s:
            raise ScenarioError(f"{key}.at_s = {at:g}: the previous phase's morph runs until {prev.morph_end_s:g} s")
        ticks = at / period
        if abs(ticks - round(ticks)) > 1e-6:
            raise ScenarioError(
                f"{key}.at_s = {at:g} is not on the control grid (multiples of {period:g} s at"
                f" agents.rate_hz = {scenario.rate_hz:g}): every agent switches on a tick"
            )
        nxt = entries[i + 1].at_s if i + 1 < len(entries) else scenario.duration_s
        if morph < 0.0 or at + morph > min(nxt, scenario.duration_s):
            raise ScenarioError(f"{key}.morph_s = {morph:g}: must be >= 0 and end by the next switch ({nxt:g} s)")
        changes = []
        v, w = prev.velocity_m_s, prev.angular_velocity_rad_s
        if p.motion is not None:
            v, w = _motion(f"{key}.motion", p.motion, m)
            changes.append("motion")
        shape, edges, gain, start = prev.positions_m, prev.edges, prev.gain, None
        if p.formation is not None:
            if morph <= 0.0:
                raise ScenarioError(f"{key}.morph_s: a new [{key}.formation] needs morph_s > 0 (a morph, not a jump)")
            given = _matrix(f"{key}.formation.positions", p.formation.positions, n, m)
            if p.formation.edges is not None:
                edges = _edges(f"{key}.formation", p.formation.edges, given)
            if p.formation.gain is not None:
                gain = _positive(f"{key}.formation.gain", p.formation.gain)
            start = prev.scale_at(at) * prev.positions_m
            shape = given - given.mean(axis=0) + start.mean(axis=0)
            changes.append("formation")
        elif morph > 0.0:
            raise ScenarioError(f"{key}.morph_s = {morph:g}: a morph needs a [{key}.formation]")
        if p.scaling is not None:
            origin = at + morph
            spec = _signal(f"{key}.scaling", p.scaling, nxt - origin)
            k = (1.0 if start is not None else prev.scale_at(at)) / float(scaling_signals.scale_of_t(spec, 0.0))
            changes.append("scaling")
        elif start is not None:
            spec, origin, k = ScalingNone(), at + morph, 1.0
        else:
            spec, origin, k = prev.scaling, prev.scaling_origin_s, prev.scale_base
        if start is not None:
            loop = _check_morph(key, start, shape, edges, gain, scenario.rate_hz, p)
        else:
            _shape_problem(key, shape, edges)
            loop = _loop_gain(key, shape, edges, gain, scenario.rate_hz)
        if not changes:
            raise ScenarioError(f"{key}: changes nothing (give [{key}.motion], [{key}.scaling] or [{key}.formation])")
        phases.append(Phase(
            index=i + 1, at_s=at, morph_s=morph, positions_m=shape, edges=edges, gain=gain,
            velocity_m_s=np.asarray(v, dtype=float), angular_velocity_rad_s=w, scaling=spec,
            scaling_origin_s=origin, scale_base=k, from_positions_m=start, loop_gain=loop,
            name=p.name or f"phase {i + 1}", changes=tuple(changes),
        ))
    loop_gain = max(ph.loop_gain for ph in phases)
    return dataclasses.replace(scenario, phases=tuple(phases[1:]), loop_gain=loop_gain)


def design_phases(scenario: Scenario, base: Design | None = None) -> list[Design]:
    """The design of every phase ([base, phase 1, ...]); phase k's at its own shape (scale 1)."""
    out = [base if base is not None else design_formation(scenario)]
    for p in scenario.phases:
        try:
            out.append(design_parameters(p.positions_m, p.edges, velocity_m_s=p.velocity_m_s,
                                         angular_velocity_rad_s=p.angular_velocity_rad_s))
        except DesignError as exc:
            raise DesignError(f"phases[{p.index - 1}]: {exc}") from None
    return out


# --- one phase as a file (swarm-ground phase) -------------------------------------------------


def parse_phase_file(text: str, at_s: float | None, where: str = "phase") -> dict[str, Any]:
    """A phase file (the keys of one [[phases]] entry at top level: at_s, morph_s, [motion],
    [scaling], [formation]) as a [[phases]] table; at_s from the file unless given."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: TOML syntax error: {exc}") from None
    if at_s is not None:
        table["at_s"] = float(at_s)
    if "at_s" not in table:
        raise ScenarioError(f"{where}: at_s: missing (give --at S or at_s = ... in the file)")
    return table


def _value(x: Any) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int | float):
        if not math.isfinite(float(x)):
            raise ScenarioError(f"phase: {x} is not a finite number")
        return repr(x)
    if isinstance(x, str):
        return '"' + x.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(x, list | tuple):
        return "[" + ", ".join(_value(v) for v in x) + "]"
    raise ScenarioError(f"phase: a value of type {type(x).__name__} cannot be written")


def phase_toml(table: dict[str, Any]) -> str:
    """TOML text of one [[phases]] entry (to append to a scenario's text)."""
    lines = ["", "[[phases]]"]
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    lines += [f"{k} = {_value(v)}" for k, v in table.items() if k not in subs]
    for name, sub in subs.items():
        lines.append(f"[phases.{name}]")
        lines += [f"{k} = {_value(v)}" for k, v in sub.items()]
    return "\n".join(lines) + "\n"
