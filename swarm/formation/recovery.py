"""A scenario's [recovery]: what the fleet does when an agent is lost, and the framework of the
agents that fly on (pure: no I/O, no clock).

    [recovery]
    on_agent_lost = "reform"   # "pause" (the default: its neighbours hold, as before) | "reform"
    lost_after_s = 3.0         # liveliness gone this long (mission time): the agent is lost

With "reform" the ground station (ground_station/reform.py) designs the framework of the
members still flying (survivor_framework): the same desired shape p* without the lost agents,
with every original edge among them; when that is not infinitesimally rigid it adds the fewest
edges of that shape that make it so, the shortest first (greedy on the rigidity matroid: a
candidate is taken only if it raises the rank of the rigidity matrix, so exactly rank-deficit
edges are added; when the kept edges are independent, e.g. the original framework is minimally
rigid, the result is minimally rigid). An agent left with degenerate incident directions gets
its shortest edges that fix them (beyond minimal rigidity: the law needs m directions per agent).
The framework is designed again (the per-agent minimum-norm design, swarm/formation/design.py)
for the motion the mission flies (the base's velocity, angular velocity and scaling: the shape
turns about the survivors' own centroid) and each member gets it as one more phase
(swarm/formation/phase_law.py) switching at a common instant: the switch mechanism of
[[phases]]. An agent that comes back brings the original framework back at the next switch.

Checked when the scenario is loaded, before anything starts (errors name `recovery.key` and
the value): the keys and their types, on_agent_lost one of the two, lost_after_s finite and > 0;
with "reform": no [[phases]] (not supported together yet), and the loss of any one agent
leaves a framework that can be made rigid and is stable on the sampled loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import msgspec
import numpy as np

from swarm.errors import DesignError, RigidityError, ScenarioError
from swarm.formation.rigidity import check_rigidity, required_rank

if TYPE_CHECKING:
    from swarm.formation.design import Design
    from swarm.formation.scenario import Scenario
    from swarm.messages import AgentConfig

__all__ = [
    "ON_AGENT_LOST",
    "Recovery",
    "SubFramework",
    "attach_recovery",
    "parse_recovery",
    "survivor_framework",
    "check_reformable",
    "single_losses",
    "added_edge_id",
    "reform_configs",
]

ON_AGENT_LOST = ("pause", "reform")
RANK_TOL = 1e-9  # a candidate row whose residual is below this (relative) adds no rank


class _RecoveryFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    on_agent_lost: str = "pause"
    lost_after_s: float = 3.0


@dataclass(frozen=True)
class Recovery:
    """What the fleet does when an agent's liveliness is gone for lost_after_s of mission time."""

    on_agent_lost: Literal["pause", "reform"] = "pause"
    lost_after_s: float = 3.0

    @property
    def reform(self) -> bool:
        return self.on_agent_lost == "reform"


@dataclass(frozen=True)
class SubFramework:
    """The framework of `members` (0-based agent indices, sorted) on the full shape's indices.

    edges (E', 2) 0-based, in the full numbering: the original edges among the members (in
    their original order) then the added ones (in the order they were added)."""

    members: tuple[int, ...]
    edges: np.ndarray
    kept: tuple[int, ...]  # indices into the original edge list
    added: tuple[tuple[int, int], ...]  # 0-based pairs (a < b), in the order added

    def local(self) -> tuple[np.ndarray, dict[int, int]]:
        """(edges in the members' own 0-based numbering, full index -> local index)."""
        where = {a: k for k, a in enumerate(self.members)}
        return np.array([[where[i], where[j]] for i, j in self.edges.tolist()], dtype=int).reshape(-1, 2), where


def parse_recovery(table: dict[str, Any], scenario: Scenario) -> Recovery:
    """Validate the [recovery] table; ScenarioError names `recovery.key` and the value."""
    from swarm.formation.scenario import _decode_error

    try:
        entry = msgspec.convert(table, _RecoveryFile)
    except msgspec.ValidationError as exc:
        raise _decode_error(exc, prefix=".recovery") from None
    if entry.on_agent_lost not in ON_AGENT_LOST:
        raise ScenarioError(
            f"recovery.on_agent_lost = {entry.on_agent_lost!r}: expected one of {', '.join(ON_AGENT_LOST)}"
        )
    lost = float(entry.lost_after_s)
    if not math.isfinite(lost):
        raise ScenarioError(f"recovery.lost_after_s = {entry.lost_after_s}: not a finite number")
    if lost <= 0.0:
        raise ScenarioError(f"recovery.lost_after_s = {lost:g}: must be > 0 (seconds of mission time)")
    recovery = Recovery(on_agent_lost=entry.on_agent_lost, lost_after_s=lost)  # type: ignore[arg-type]
    if recovery.reform:
        if scenario.phases:
            raise ScenarioError(
                'recovery.on_agent_lost = "reform": not supported with [[phases]] yet (a reform'
                " flies on with the base motion and scaling); use \"pause\" or drop the phases"
            )
        cut = next((f for f in scenario.faults if f.action in ("isolate", "rejoin")), None)
        if cut is not None:
            raise ScenarioError(
                f'faults[{cut.index}].action = {cut.action!r}: not supported with recovery.on_agent_lost'
                ' = "reform" yet (a rejoined agent\'s new Zenoh session reaches the peers of the edges'
                " a later switch gives it only once scouting links them: a neighbour waited 5 s for"
                ' its states); use stop / cont, or on_agent_lost = "pause"'
            )
        check_reformable(scenario)
    return recovery


def attach_recovery(scenario: Scenario, table: dict[str, Any]) -> Scenario:
    """The scenario with its [recovery] validated."""
    return dataclasses.replace(scenario, recovery=parse_recovery(table, scenario))


# --- the survivors' framework -----------------------------------------------------------------


def _row(positions_m: np.ndarray, i: int, j: int) -> np.ndarray:
    """The rigidity matrix row of edge (i, j) with the unit vector (well conditioned)."""
    n, m = positions_m.shape
    z = positions_m[i] - positions_m[j]
    u = z / np.linalg.norm(z)
    row = np.zeros(n * m)
    row[i * m:(i + 1) * m] = u
    row[j * m:(j + 1) * m] = -u
    return row


class _RowSpace:
    """An orthonormal basis of the rows taken so far: does a new row raise the rank?"""

    def __init__(self, width: int) -> None:
        self.basis = np.zeros((0, width))

    def residual(self, row: np.ndarray) -> np.ndarray:
        r = row - self.basis.T @ (self.basis @ row)
        return r - self.basis.T @ (self.basis @ r)  # twice: Gram-Schmidt loses orthogonality once

    def add(self, row: np.ndarray) -> bool:
        r = self.residual(row)
        norm = float(np.linalg.norm(r))
        if norm <= RANK_TOL * max(float(np.linalg.norm(row)), 1.0):
            return False
        self.basis = np.vstack([self.basis, r / norm])
        return True

    @property
    def rank(self) -> int:
        return int(self.basis.shape[0])


def _direction_rank(vectors: list[np.ndarray]) -> int:
    if not vectors:
        return 0
    u = np.array(vectors, dtype=float)
    return int(np.linalg.matrix_rank(u / np.linalg.norm(u, axis=1)[:, None], tol=1e-6))


def survivor_framework(positions_m: np.ndarray, edges: np.ndarray, members: Iterable[int]) -> SubFramework:
    """The members' framework on the same shape (0-based indices): the original edges among them,
    plus, when that is not infinitesimally rigid, the fewest edges of the shape that make it so,
    shortest first (ties by agent ids). RigidityError when no framework of these members is
    usable (fewer than two, all collinear in 2D / coplanar in 3D)."""
    positions_m = np.asarray(positions_m, dtype=float)
    group = tuple(sorted(set(int(a) for a in members)))
    m = positions_m.shape[1]
    names = ", ".join(str(a + 1) for a in group)
    if len(group) < 2:
        raise RigidityError(f"agents {names or '-'}: fewer than two agents make no formation")
    sub = positions_m[list(group)]
    where = {a: k for k, a in enumerate(group)}
    kept = tuple(k for k, (i, j) in enumerate(edges.tolist()) if i in where and j in where)
    space = _RowSpace(len(group) * m)
    for k in kept:
        i, j = edges[k]
        space.add(_row(sub, where[int(i)], where[int(j)]))
    joined = {frozenset((int(edges[k][0]), int(edges[k][1]))) for k in kept}
    candidates = sorted(
        (float(np.linalg.norm(positions_m[a] - positions_m[b])), a, b)
        for a, b in itertools.combinations(group, 2)
        if frozenset((a, b)) not in joined
    )
    need = required_rank(len(group), m)
    added: list[tuple[int, int]] = []
    for _d, a, b in candidates:
        if space.rank >= need:
            break
        if space.add(_row(sub, where[a], where[b])):
            added.append((a, b))
            joined.add(frozenset((a, b)))
    if space.rank < need:
        shape = "collinear" if m == 2 else "coplanar"
        raise RigidityError(
            f"agents {names}: no framework of them is rigid (rank {space.rank} < {need}: the shape"
            f" of these agents is {shape})"
        )
    all_edges = [edges[k].tolist() for k in kept] + [list(p) for p in added]
    # The law needs m independent incident directions at every agent (rigidity.py): an agent
    # short of them gets its shortest edges that add a direction.
    for a in group:
        mine = [positions_m[j if i == a else i] - positions_m[a] for i, j in all_edges if a in (i, j)]
        if _direction_rank(mine) >= m:
            continue
        for _d, b in sorted(
            (float(np.linalg.norm(positions_m[b] - positions_m[a])), b)
            for b in group if b != a and frozenset((a, b)) not in joined
        ):
            if _direction_rank([*mine, positions_m[b] - positions_m[a]]) > _direction_rank(mine):
                pair = (min(a, b), max(a, b))
                added.append(pair)
                all_edges.append(list(pair))
                joined.add(frozenset(pair))
                mine.append(positions_m[b] - positions_m[a])
                if _direction_rank(mine) >= m:
                    break
    local = np.array([[where[i], where[j]] for i, j in all_edges], dtype=int)
    report = check_rigidity(sub, local)
    if not report.ok:
        raise RigidityError(f"agents {names}: " + "; ".join(report.problems))
    return SubFramework(
        members=group, edges=np.array(all_edges, dtype=int).reshape(-1, 2), kept=kept, added=tuple(added),
    )


def added_edge_id(n_agents: int, n_edges: int, a: int, b: int) -> int:
    """The id of an added edge (0-based agents a, b): after the scenario's edges, one id per
    pair of agents, the same in every reform (so a report can follow it)."""
    lo, hi = min(a, b), max(a, b)
    index = lo * n_agents - lo * (lo + 1) // 2 + (hi - lo - 1)  # rank of (lo, hi) among pairs
    return n_edges + 1 + index


def _sub_loop_gain(scenario: Scenario, sub: SubFramework) -> float:
    from swarm.formation.scenario import fastest_mode

    local, _where = sub.local()
    return scenario.gain * fastest_mode(scenario.positions_m[list(sub.members)], local) / scenario.rate_hz


def _check_sub(scenario: Scenario, sub: SubFramework, what: str) -> None:
    """The members' framework stable on the sampled loop with the hold lead the agents fly."""
    from swarm.formation.scenario import LOOP_GAIN_LIMIT

    a = _sub_loop_gain(scenario, sub)
    lead = scenario.effective_hold_lead
    if a * (1.0 + 2.0 * lead) >= LOOP_GAIN_LIMIT:
        raise ScenarioError(
            f"{what}: the framework of the survivors is unstable on the sampled loop at agents.rate_hz"
            f" = {scenario.rate_hz:g} (T c lambda_max = {a:.2f} with hold lead {lead:g}: limit"
            f" {LOOP_GAIN_LIMIT / (1.0 + 2.0 * lead):.2f}); lower formation.gain or raise the rate"
        )


def single_losses(scenario: Scenario) -> list[tuple[int, SubFramework]]:
    """(lost agent id, the survivors' framework) for the loss of each one agent; ScenarioError
    names the agent whose loss leaves no usable framework."""
    n = scenario.n_agents
    out = []
    for lost in range(n):
        what = f'recovery.on_agent_lost = "reform": without agent {lost + 1}'
        try:
            sub = survivor_framework(scenario.positions_m, scenario.edges, [a for a in range(n) if a != lost])
        except RigidityError as exc:
            raise ScenarioError(f"{what} the survivors cannot fly a rigid formation: {exc}") from None
        _check_sub(scenario, sub, what)
        out.append((lost + 1, sub))
    return out


def check_reformable(scenario: Scenario) -> None:
    """The loss of any one agent leaves a usable framework (ScenarioError names the agent)."""
    single_losses(scenario)


# --- the survivors' shares --------------------------------------------------------------------


def _share(design: Design, k: int, tail_side: bool, cls: Any) -> Any:
    side = "mu" if tail_side else "mu_tilde"
    return cls(**{name: float(getattr(design.component(name), side)[k]) for name in ("translation", "rotation", "scaling")})


def reform_configs(
    scenario: Scenario,
    base: Design,
    current: dict[int, AgentConfig],
    members: Sequence[int],
    at_s: float,
    config_id: int,
) -> tuple[dict[int, AgentConfig], SubFramework]:
    """Each member's (1-based ids) configuration for a switch at mission time at_s to the
    members' framework: its current configuration with one more phase (the next number after
    every member's), which flies the base's motion and scaling on the members' framework.
    The members' framework is the scenario's own when every agent is a member."""
    from swarm.formation.design import design_parameters
    from swarm.formation.plan import omega_to_wire
    from swarm.messages import ConfigPhase, MuComponents, PhaseEdge

    missing = [a for a in members if a not in current]
    if missing:
        raise DesignError(f"no current configuration of agents {missing}")
    sub = survivor_framework(scenario.positions_m, scenario.edges, [a - 1 for a in members])
    _check_sub(scenario, sub, f"agents {', '.join(str(a) for a in sorted(members))}")
    local, _where = sub.local()
    shape = scenario.positions_m[list(sub.members)]
    design = design_parameters(
        shape, local, velocity_m_s=np.asarray(base.velocity_m_s, dtype=float),
        angular_velocity_rad_s=base.angular_velocity_rad_s,
    )
    n, e_count = scenario.n_agents, scenario.n_edges
    ids = [k + 1 for k in sub.kept] + [added_edge_id(n, e_count, a, b) for a, b in sub.added]
    d_star = np.linalg.norm(shape[local[:, 0]] - shape[local[:, 1]], axis=1)
    number = 1 + max((p.phase for a in members for p in current[a].phases), default=0)
    out: dict[int, AgentConfig] = {}
    for agent in sorted(members):
        edges = []
        for k, (tail, head) in enumerate(sub.edges.tolist()):
            if agent - 1 in (tail, head):
                edges.append(PhaseEdge(
                    edge=ids[k], tail=tail + 1, head=head + 1, d_star_m=float(d_star[k]),
                    mu=_share(design, k, agent - 1 == tail, MuComponents),
                ))
        edges.sort(key=lambda e: e.edge)
        phase = ConfigPhase(
            phase=number, at_s=float(at_s), edges=edges, gain=scenario.gain, scaling=scenario.scaling,
            velocity=[float(x) for x in np.asarray(base.velocity_m_s, dtype=float)],
            angular_velocity=omega_to_wire(base.angular_velocity_rad_s),
        )
        cfg = current[agent]
        out[agent] = msgspec.structs.replace(cfg, config_id=int(config_id), phases=[*cfg.phases, phase])
    return out, sub
