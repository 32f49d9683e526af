"""`swarm design SCENARIO [--json] [--method per_agent|kernel]`: validate, check rigidity, print the design.

Exit 0 with the design; exit 2 with a message naming the problem (bad key, agent without
independent directions, non-rigid shape, ill-posed scaling, inconsistent explicit parameters).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from swarm.errors import SwarmError
from swarm.formation.design import COMPONENTS, Design, design_formation, produced_velocities
from swarm.formation.graph import neighbours
from swarm.formation.plan import omega_to_wire
from swarm.formation.scenario import Scenario, load_scenario

__all__ = ["design_json", "format_design", "main"]


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a).ravel()]


def design_json(scenario: Scenario, design: Design) -> dict[str, Any]:
    """The JSON of docs/design.md: agents, edges (1-based ids, mu / mu_tilde by component), rigidity."""
    p, e = scenario.positions_m, scenario.edges
    velocity = {
        name: produced_velocities(p, e, design.component(name).mu, design.component(name).mu_tilde)
        for name in COMPONENTS
    }
    nbrs = neighbours(scenario.n_agents, e)
    agents = [
        {
            "id": i + 1,
            "position": _floats(p[i]),
            "neighbours": [j + 1 for j in nbrs[i]],
            "velocity": {name: _floats(velocity[name][i]) for name in COMPONENTS},
        }
        for i in range(scenario.n_agents)
    ]
    d_star = scenario.desired_distances_m
    edges = [
        {
            "id": k + 1,
            "tail": int(tail) + 1,
            "head": int(head) + 1,
            "distance": float(d_star[k]),
            "mu": {name: float(design.component(name).mu[k]) for name in COMPONENTS},
            "mu_tilde": {name: float(design.component(name).mu_tilde[k]) for name in COMPONENTS},
        }
        for k, (tail, head) in enumerate(e.tolist())
    ]
    return {
        "scenario": scenario.name,
        "dims": scenario.dims,
        "method": design.method,
        "motion": {
            "velocity_m_s": _floats(design.velocity_m_s),
            "angular_velocity_rad_s": omega_to_wire(design.angular_velocity_rad_s),
            "scaling": {"kind": type(scenario.scaling).__name__.removeprefix("Scaling").lower()},
            "compensate_rotation": scenario.compensate_rotation,
            "sources": dict(design.sources),
        },
        "agents": agents,
        "edges": edges,
        "rigidity": scenario.rigidity.to_dict(),
        # The sampled loop (scenario.fastest_mode): T c lambda_max, stable below 2, and the
        # hold lead the agents use for it.
        "sampling": {
            "rate_hz": scenario.rate_hz,
            "gain": scenario.gain,
            "loop_gain": scenario.loop_gain,
            "hold_lead": scenario.effective_hold_lead,
            "hold_lead_asked": scenario.hold_lead,
        },
    }


def format_design(doc: dict[str, Any]) -> str:
    """Human-readable summary of design_json's output."""
    rig = doc["rigidity"]
    motion = doc["motion"]
    lines = [
        f"scenario {doc['scenario']}: {rig['agents']} agents, {rig['edges']} edges, {doc['dims']}D",
        f"rigidity: rank {rig['rank']} of {rig['required_rank']} (infinitesimally rigid:"
        f" {rig['infinitesimally_rigid']}, minimally rigid: {rig['minimally_rigid']}),"
        f" bearing kernel {rig['bearing_kernel_dim']} (bearing rigid: {rig['bearing_rigid']}),"
        f" smallest direction singular value {rig['min_direction_singular_value']:.3g} [{rig['method']}]",
        f"motion: velocity {motion['velocity_m_s']} m/s, angular velocity"
        f" {motion['angular_velocity_rad_s']} rad/s, scaling {motion['scaling']['kind']}"
        f" (sources: {', '.join(f'{k} {v}' for k, v in motion['sources'].items())}; method {doc['method']})",
        f"sampling: {doc['sampling']['rate_hz']:g} Hz, gain {doc['sampling']['gain']:g}: T c lambda_max"
        f" {doc['sampling']['loop_gain']:.3f} (stable below 2), hold lead {doc['sampling']['hold_lead']:.3g}"
        f" of a period (asked {doc['sampling']['hold_lead_asked']:g})",
        "",
        f"{'edge':>5} {'tail':>5} {'head':>5} {'d* (m)':>10}"
        f" {'mu_v':>10} {'mu_w':>10} {'mu_s':>10} {'~mu_v':>10} {'~mu_w':>10} {'~mu_s':>10}",
    ]
    for edge in doc["edges"]:
        mu, mt = edge["mu"], edge["mu_tilde"]
        lines.append(
            f"{edge['id']:>5} {edge['tail']:>5} {edge['head']:>5} {edge['distance']:>10.4f}"
            f" {mu['translation']:>10.4f} {mu['rotation']:>10.4f} {mu['scaling']:>10.4f}"
            f" {mt['translation']:>10.4f} {mt['rotation']:>10.4f} {mt['scaling']:>10.4f}"
        )
    lines.append("(mu: tail side, ~mu: head side; scaling per unit ds/dt)")
    return "\n".join(lines)


def _phase_json(p: Any) -> dict[str, Any]:
    """One phase of a mission (swarm.formation.phases.Phase), validated and designed."""
    return {
        "phase": p.index, "name": p.name, "at_s": p.at_s, "morph_s": p.morph_s,
        "changes": list(p.changes), "velocity_m_s": _floats(p.velocity_m_s),
        "angular_velocity_rad_s": omega_to_wire(p.angular_velocity_rad_s),
        "scaling": type(p.scaling).__name__.removeprefix("Scaling").lower(),
        "scale_base": p.scale_base, "edges": len(p.edges), "loop_gain": p.loop_gain,
    }


def _phase_line(p: dict[str, Any]) -> str:
    morph = f", morph {p['morph_s']:g} s" if p["morph_s"] else ""
    return (
        f"phase {p['phase']} {p['name']!r} at {p['at_s']:g} s ({', '.join(p['changes'])}{morph}):"
        f" velocity {p['velocity_m_s']} m/s, angular velocity {p['angular_velocity_rad_s']} rad/s,"
        f" scaling {p['scaling']} x {p['scale_base']:.4g}, {p['edges']} edges, T c lambda_max"
        f" {p['loop_gain']:.3f}"
    )


def _recovery_json(scenario: Scenario) -> dict[str, Any] | None:
    """[recovery], and with "reform" the survivors' framework after the loss of each one agent."""
    rec = scenario.recovery
    if rec is None:
        return None
    out: dict[str, Any] = {"on_agent_lost": rec.on_agent_lost, "lost_after_s": rec.lost_after_s}
    if rec.reform:
        from swarm.formation.recovery import single_losses

        out["without"] = [
            {"agent": agent, "edges": int(len(sub.edges)), "added_edges": [[a + 1, b + 1] for a, b in sub.added]}
            for agent, sub in single_losses(scenario)
        ]
    return out


def _recovery_lines(doc: dict[str, Any] | None) -> str:
    if doc is None:
        return ""
    lines = [f"\nrecovery: on_agent_lost {doc['on_agent_lost']!r} after {doc['lost_after_s']:g} s"]
    for row in doc.get("without", []):
        plus = ", ".join(f"{a}-{b}" for a, b in row["added_edges"]) or "none"
        lines.append(f"  without agent {row['agent']}: {row['edges']} edges, added {plus}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="swarm design", description="Validate a scenario and print its design."
    )
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument("--json", action="store_true", help="print the design as JSON")
    parser.add_argument("--method", choices=("per_agent", "kernel"), default="per_agent")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        design = design_formation(scenario, method=args.method)
    except SwarmError as exc:
        print(f"swarm design: {exc}", file=sys.stderr)
        return 2
    doc = design_json(scenario, design)
    doc["phases"] = [_phase_json(p) for p in scenario.phases]
    doc["recovery"] = _recovery_json(scenario)
    text = format_design(doc) + "".join(f"\n{_phase_line(p)}" for p in doc["phases"])
    text += _recovery_lines(doc["recovery"])
    print(json.dumps(doc, indent=2) if args.json else text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
