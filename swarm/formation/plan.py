"""From a scenario and its design to what the ground station sends (pure: no I/O, no clock).

- make_design_record: the whole design, published on swarm/<fleet>/ground/design and recorded.
- make_agent_configs: one AgentConfig per agent holding ONLY that agent's share: its incident
  edges, with its own side of each parameter (mu_k where it is the tail, mu_tilde_k where it is
  the head), the gain, the scaling signal, its own altitude and its share of [safety] (the
  fence shifted into its home frame: swarm.formation.safety.agent_share).
Edge ids are 1-based (position in the scenario's edge list); agent ids are 1-based.
"""

from __future__ import annotations

import numpy as np

from swarm.formation.design import Design
from swarm.formation.safety import agent_share
from swarm.formation.scenario import Scenario, takeoff_altitudes_m
from swarm.messages import (
    AgentConfig,
    ConfigEdge,
    ConfigPhase,
    DesignEdge,
    DesignRecord,
    MuComponents,
    PhaseEdge,
)

__all__ = ["make_design_record", "make_agent_configs", "omega_to_wire", "phase_shares"]


def omega_to_wire(omega: float | np.ndarray) -> float | list[float]:
    """Angular velocity as the wire carries it: a float in 2D, [wx, wy, wz] in 3D."""
    arr = np.asarray(omega, dtype=float)
    return float(arr) if arr.ndim == 0 else [float(x) for x in arr]


def _mu(design: Design, k: int, tail_side: bool) -> MuComponents:
    side = "mu" if tail_side else "mu_tilde"
    return MuComponents(
        translation=float(getattr(design.translation, side)[k]),
        rotation=float(getattr(design.rotation, side)[k]),
        scaling=float(getattr(design.scaling, side)[k]),
    )


def make_design_record(
    scenario: Scenario, design: Design, fleet: str, *, stamp_ns: int = 0
) -> DesignRecord:
    """The DesignRecord of a scenario's design (stamp_ns: when it is published, wall clock)."""
    d_star = scenario.desired_distances_m
    edges = [
        DesignEdge(
            id=k + 1,
            tail=int(tail) + 1,
            head=int(head) + 1,
            distance=float(d_star[k]),
            mu=_mu(design, k, True),
            mu_tilde=_mu(design, k, False),
        )
        for k, (tail, head) in enumerate(scenario.edges.tolist())
    ]
    rigidity = scenario.rigidity.to_dict()
    rigidity["design_method"] = design.method
    rigidity["sources"] = dict(design.sources)
    return DesignRecord(
        fleet=fleet,
        scenario=scenario.name,
        stamp_ns=int(stamp_ns),
        dims=scenario.dims,
        positions=scenario.positions_m.tolist(),
        gain=scenario.gain,
        velocity=[float(x) for x in design.velocity_m_s],
        angular_velocity=omega_to_wire(design.angular_velocity_rad_s),
        scaling=scenario.scaling,
        scale_compensated_rotation=scenario.compensate_rotation,
        edges=edges,
        rigidity=rigidity,
        scenario_toml=scenario.source_toml,
    )


def make_agent_configs(
    scenario: Scenario, design: Design, fleet: str, config_id: int
) -> dict[int, AgentConfig]:
    """agent id (1-based) -> its AgentConfig, with only its incident edges, in edge-id order."""
    d_star = scenario.desired_distances_m
    altitude_m = takeoff_altitudes_m(scenario)
    phases = phase_shares(scenario, design) if scenario.phases else {}
    shares: dict[int, list[ConfigEdge]] = {i + 1: [] for i in range(scenario.n_agents)}
    for k, (tail, head) in enumerate(scenario.edges.tolist()):
        for agent, tail_side in ((tail, True), (head, False)):
            shares[agent + 1].append(
                ConfigEdge(
                    edge=k + 1,
                    tail=tail + 1,
                    head=head + 1,
                    d_star_m=float(d_star[k]),
                    mu=_mu(design, k, tail_side),
                )
            )
    return {
        agent_id: AgentConfig(
            fleet=fleet,
            agent_id=agent_id,
            config_id=int(config_id),
            dims=scenario.dims,
            edges=edges,
            gain=scenario.gain,
            scaling=scenario.scaling,
            scale_compensated_rotation=scenario.compensate_rotation,
            rate_hz=scenario.rate_hz,
            neighbour_timeout_s=scenario.neighbour_timeout_s,
            hold_lead_s=scenario.effective_hold_lead / scenario.rate_hz,
            altitude_m=float(altitude_m[agent_id - 1]),
            phases=phases.get(agent_id, []),
            safety=agent_share(scenario.safety, scenario.initial_positions_m[agent_id - 1]),
            pause_for_lost=not (scenario.recovery is not None and scenario.recovery.reform),
        )
        for agent_id, edges in shares.items()
    }


def _vec(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float)]


def phase_shares(scenario: Scenario, design: Design) -> dict[int, list[ConfigPhase]]:
    """agent id -> its share of every phase after the base (swarm.formation.phases): its
    incident edges of the phase with its own side of the phase's design, and for a morph the
    ends of its edges' relative vectors and of its own offset from the centroid."""
    from swarm.formation.phases import design_phases

    designs = design_phases(scenario, design)
    out: dict[int, list[ConfigPhase]] = {i + 1: [] for i in range(scenario.n_agents)}
    for phase, pdesign in zip(scenario.phases, designs[1:], strict=True):
        d_star = phase.desired_distances_m
        b = phase.positions_m
        a = phase.from_positions_m
        own: dict[int, list[PhaseEdge]] = {i: [] for i in out}
        for k, (tail, head) in enumerate(phase.edges.tolist()):
            for agent, tail_side in ((tail, True), (head, False)):
                own[agent + 1].append(PhaseEdge(
                    edge=k + 1, tail=tail + 1, head=head + 1, d_star_m=float(d_star[k]),
                    mu=_mu(pdesign, k, tail_side),
                    z_from_m=_vec(a[tail] - a[head]) if a is not None else [],
                    z_to_m=_vec(b[tail] - b[head]) if a is not None else [],
                ))
        centre = b.mean(axis=0)
        for agent, edges in own.items():
            out[agent].append(ConfigPhase(
                phase=phase.index, at_s=phase.at_s, morph_s=phase.morph_s, edges=edges,
                gain=phase.gain, scaling=phase.scaling, scaling_origin_s=phase.scaling_origin_s,
                scale_base=phase.scale_base, velocity=_vec(phase.velocity_m_s),
                angular_velocity=omega_to_wire(phase.angular_velocity_rad_s),
                r_from_m=_vec(a[agent - 1] - a.mean(axis=0)) if a is not None else [],
                r_to_m=_vec(b[agent - 1] - centre) if a is not None else [],
            ))
    return out
