"""A mission in phases as one agent flies it (pure: no I/O, no clock).

Which phase a tick flies: the last ConfigPhase whose switch instant t0 + at_s is at or before
the tick, compared in integer nanoseconds of mission time (control_ns - t0_ns); none = the base
configuration (phase 0). Every agent decides it from its own tick instant on the common mission
grid, so the whole fleet switches on the same tick and nobody waits for a message at the switch.

What the law flies in a phase (the tick's phase, evaluated at the law's instant t = tick +
hold lead, like the rest of the law):
- no morph, or after it: d_k(t) = S(t) d_k*, S(t) = scale_base * (1 + s(t - scaling_origin_s)),
  mu(t) = mu_v + f(t) mu_omega + S'(t) mu_s (f = S with compensated rotation, else 1);
- during a morph (at_s <= t < at_s + morph_s) the desired shape moves from the shape A held at
  the switch to the phase's shape B (both centred on the same centroid):
      p*(t) = (1 - h) A + h B,  h = 3 tau^2 - 2 tau^3,  tau = (t - at_s) / morph_s,
  so every desired relative vector is z*_k(t) = (1 - h) z_from_k + h z_to_k and the agent flies
  d_k(t) = |z*_k(t)|. Its parameters are the paper's feed-forward redesigned at every tick for
  the shape of that instant: the minimum-norm share of agent i (the per-agent solve of
  swarm/formation/design.py) that produces u_i* = v + w x r_i(t) + h'(t) (r_to_i - r_from_i),
  the phase's rigid motion plus the morph's own velocity. At e = 0 the law then gives exactly
  the desired trajectory (the morphing shape moving as the phase says): the errors obey the
  same linearised dynamics as for a fixed shape, locally exponentially stable while every
  intermediate shape is infinitesimally rigid with enough incident directions per agent, which
  the ground station checks along the whole morph before take-off.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import msgspec

from swarm.errors import DesignError, ScalingError
from swarm.formation import law, scaling
from swarm.messages import AgentConfig, ConfigEdge, ConfigPhase, PhaseEdge

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "smoothstep",
    "phase_of",
    "phase_edges",
    "all_neighbours",
    "law_terms",
    "check_phases",
    "update_problem",
]

EdgeShare = ConfigEdge | PhaseEdge


def smoothstep(tau: float) -> tuple[float, float]:
    """(h, dh/dtau) of h = 3 tau^2 - 2 tau^3 on [0, 1] (clipped outside)."""
    tau = min(max(tau, 0.0), 1.0)
    return tau * tau * (3.0 - 2.0 * tau), 6.0 * tau * (1.0 - tau)


def phase_of(config: AgentConfig, mission_ns: int) -> ConfigPhase | None:
    """The phase a tick at mission time mission_ns (ns since t0) flies; None = the base."""
    active = None
    for phase in config.phases:
        if mission_ns >= round(phase.at_s * 1e9):
            active = phase
    return active


def phase_edges(config: AgentConfig, phase: ConfigPhase | None) -> list[EdgeShare]:
    return list(config.edges) if phase is None else list(phase.edges)


def _others(me: int, edges: list[EdgeShare]) -> list[int]:
    out: list[int] = []
    for e in edges:
        other = e.head if e.tail == me else e.tail
        if other not in out:
            out.append(other)
    return out


def all_neighbours(config: AgentConfig) -> list[int]:
    """Every neighbour of this agent in any phase (the states it follows)."""
    out = _others(config.agent_id, list(config.edges))
    for phase in config.phases:
        out += [n for n in _others(config.agent_id, list(phase.edges)) if n not in out]
    return out


def _omega_cross(w: float | list[float], r: np.ndarray) -> np.ndarray:
    import numpy as np

    if r.shape[0] == 2:
        return float(w) * np.array([-r[1], r[0]])  # type: ignore[arg-type]
    return np.cross(np.asarray(w, dtype=float), r)


def _morph_terms(phase: ConfigPhase, dims: int, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    # numpy only here, during a morph: an agent that flies none never imports it.
    import numpy as np

    h, dh_dtau = smoothstep((t_s - phase.at_s) / phase.morph_s)
    dh = dh_dtau / phase.morph_s
    z_from = np.array([e.z_from_m for e in phase.edges], dtype=float)
    z_to = np.array([e.z_to_m for e in phase.edges], dtype=float)
    z = (1.0 - h) * z_from + h * z_to
    d = np.linalg.norm(z, axis=1)
    zhat = z / d[:, None]
    r_from = np.asarray(phase.r_from_m, dtype=float)
    r_to = np.asarray(phase.r_to_m, dtype=float)
    r = (1.0 - h) * r_from + h * r_to
    u = dh * (r_to - r_from) + _omega_cross(phase.angular_velocity, r)
    if phase.velocity:
        u = u + np.asarray(phase.velocity, dtype=float)
    try:
        y = np.linalg.solve(zhat.T @ zhat, u)
    except np.linalg.LinAlgError as exc:  # the tick holds, saying why (control.compute_command)
        raise DesignError(str(exc)) from None
    return d, zhat @ y


def law_terms(
    config: AgentConfig, phase: ConfigPhase | None, t_s: float
) -> tuple[list[float], list[float]]:
    """(d_k(t), mu_k(t)) of this agent's edges in `phase` (phase_edges order) at mission time t_s."""
    if phase is None:
        s = float(scaling.s_of_t(config.scaling, t_s))
        ds = float(scaling.ds_of_t(config.scaling, t_s))
        f_rot = scaling.rotation_factor(config.scaling, t_s, config.scale_compensated_rotation)
        d = [(1.0 + s) * e.d_star_m for e in config.edges]
        mu = [float(law.mu_at(e.mu.translation, e.mu.rotation, e.mu.scaling, ds, f_rot)) for e in config.edges]
        return d, mu
    if phase.morph_s > 0.0 and t_s < phase.at_s + phase.morph_s:
        d_morph, mu_morph = _morph_terms(phase, config.dims, t_s)
        return d_morph.tolist(), mu_morph.tolist()
    local = t_s - phase.scaling_origin_s
    scale = phase.scale_base * float(scaling.scale_of_t(phase.scaling, local))
    ds = phase.scale_base * float(scaling.ds_of_t(phase.scaling, local))
    f_rot = scale if config.scale_compensated_rotation else 1.0
    d = [scale * e.d_star_m for e in phase.edges]
    mu = [float(law.mu_at(e.mu.translation, e.mu.rotation, e.mu.scaling, ds, f_rot)) for e in phase.edges]
    return d, mu


# --- validation (the agent's own check of what it is sent) -----------------------------------


def _finite(*values: float) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)


def _edge_problem(agent_id: int, dims: int, e: PhaseEdge, morph: bool) -> str:
    label = f"edge {e.edge} ({e.tail}->{e.head})"
    if agent_id not in (e.tail, e.head):
        return f"{label} is not incident to agent {agent_id}"
    if e.tail == e.head or e.edge < 1:
        return f"{label} is degenerate (self edge or id < 1)"
    if not _finite(e.d_star_m, e.mu.translation, e.mu.rotation, e.mu.scaling):
        return f"{label}: a non-finite distance or parameter"
    if morph:
        for name in ("z_from_m", "z_to_m"):
            z = getattr(e, name)
            if len(z) != dims or not _finite(*z) or math.hypot(*z) <= 0.0:
                return f"{label}: {name} = {z} must be a non-zero {dims}D vector (the morph's ends)"
    return ""


def _phase_problem(config: AgentConfig, p: ConfigPhase) -> str:
    dims, me = config.dims, config.agent_id
    morph = p.morph_s > 0.0
    if not p.edges:
        return "has no edges"
    if not _finite(p.at_s, p.morph_s, p.gain, p.scale_base, p.scaling_origin_s, *p.velocity):
        return "a non-finite number"
    if p.velocity and len(p.velocity) != dims:
        return f"velocity has {len(p.velocity)} components for a {dims}D formation"
    w = p.angular_velocity
    if (dims == 2) != (not isinstance(w, list)) or (isinstance(w, list) and (len(w) != 3 or not _finite(*w))):
        return f"angular_velocity = {w} is not a {'number' if dims == 2 else '[wx, wy, wz]'}"
    ids: set[int] = set()
    pairs: set[frozenset[int]] = set()
    for e in p.edges:
        if why := _edge_problem(me, dims, e, morph):
            return why
        pair = frozenset((e.tail, e.head))
        if e.edge in ids or pair in pairs:
            return f"edge {e.edge} ({e.tail}->{e.head}) appears twice"
        ids.add(e.edge)
        pairs.add(pair)
    if morph:
        for name in ("r_from_m", "r_to_m"):
            r = getattr(p, name)
            if len(r) != dims or not _finite(*r):
                return f"{name} = {r} must be a {dims}D vector (the morph's ends)"
    try:
        scaling.validate(p.scaling, 3600.0)
    except ScalingError as exc:
        return f"scaling: {exc}"
    return ""


def check_phases(config: AgentConfig) -> str:
    """Why this agent must refuse the configuration's phases ("" if they are acceptable)."""
    prev_at, prev_end, prev_n = -1.0, 0.0, 0
    for p in config.phases:
        where = f"phase {p.phase} (at_s {p.at_s:g})"
        if p.phase <= prev_n:
            return f"{where}: phases must be numbered in increasing order"
        if not p.at_s > prev_at or p.at_s < prev_end:
            return f"{where}: must switch after the previous phase (and its morph) began"
        if why := _phase_problem(config, p):
            return f"{where}: {why}"
        prev_at, prev_end, prev_n = p.at_s, p.at_s + p.morph_s, p.phase
    return ""


def update_problem(
    current: AgentConfig | None, new: AgentConfig, mission_s: float | None, lead_s: float
) -> str:
    """Why an agent in a mission (at mission time mission_s) must refuse `new` in place of
    `current` ("" if it may take it): in flight only phases that switch more than lead_s from
    now may be added, changed or withdrawn; everything else must stay as it is."""
    if current is None or mission_s is None:
        return ""
    base_now = msgspec.structs.replace(current, config_id=0, phases=[])
    base_new = msgspec.structs.replace(new, config_id=0, phases=[])
    if base_now != base_new:
        changed = [f for f in new.__struct_fields__ if getattr(base_now, f) != getattr(base_new, f)]
        return (
            f"the mission is running (t = {mission_s:.3f} s): only later phases may change, not"
            f" {', '.join(changed)}"
        )
    old = {p.phase: p for p in current.phases}
    fresh = {p.phase: p for p in new.phases}
    for number in sorted(set(old) | set(fresh)):
        before, after = old.get(number), fresh.get(number)
        if before == after:
            continue
        at_s = min(p.at_s for p in (before, after) if p is not None)
        if at_s <= mission_s + lead_s:
            what = "upload" if before is None else "change"
            return (
                f"too late: phase {number} switches at t = {at_s:.3f} s and the mission is at"
                f" t = {mission_s:.3f} s (a phase {what} must arrive more than {lead_s:g} s before"
                " its switch)"
            )
    return ""
