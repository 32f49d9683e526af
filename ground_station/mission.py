"""A scenario turned into what the ground station sends: the design record and one config per agent.

Everything is validated here, before any byte goes on the wire: the scenario (typed, rigid,
non-degenerate, well-posed scaling signal; errors name the key), the design (formation core),
and the per-agent shares (each config belongs to this fleet and its agent).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.errors import DesignError, ScenarioError
from swarm.messages import AgentConfig, DesignRecord
from swarm.net import keys

__all__ = ["Mission", "prepare_mission", "new_config_id", "edge_table", "configs_of_record"]


def new_config_id() -> int:
    """A configuration id unique per upload (wall-clock milliseconds, 31 bits)."""
    return (time.time_ns() // 1_000_000) % (2**31 - 1)


@dataclass(frozen=True)
class Mission:
    """A validated scenario with its design and the per-agent configurations."""

    path: Path
    name: str
    duration_s: float
    record: DesignRecord
    configs: dict[int, AgentConfig]
    config_id: int
    scenario: Any = field(repr=False, default=None)
    design: Any = field(repr=False, default=None)

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return tuple(sorted(self.configs))

    @property
    def fleet(self) -> str:
        return self.record.fleet


def edge_table(record: DesignRecord) -> dict[int, tuple[int, int, float]]:
    """edge id -> (tail, head, d*_m) from a design record."""
    return {e.id: (e.tail, e.head, e.distance) for e in record.edges}


def _formation_core() -> tuple[Any, Any, Any, Any]:
    # Imported lazily: `swarm-ground stop` and `monitor` work without the formation core.
    from swarm.formation.design import design_formation
    from swarm.formation.plan import make_agent_configs, make_design_record
    from swarm.formation.scenario import load_scenario

    return load_scenario, design_formation, make_design_record, make_agent_configs


def prepare_mission(path: str | Path, fleet: str, config_id: int | None = None) -> Mission:
    """Load, validate and design a scenario for `fleet`.

    Raises ScenarioError (RigidityError, ScalingError: the message names the key) or
    DesignError; never touches the network.
    """
    keys.validate_fleet(fleet)
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file {str(path)!r} does not exist")
    load_scenario, design_formation, make_design_record, make_agent_configs = _formation_core()
    scenario = load_scenario(path)
    design = design_formation(scenario)
    cid = new_config_id() if config_id is None else int(config_id)
    record = make_design_record(scenario, design, fleet, stamp_ns=time.time_ns())
    configs = dict(make_agent_configs(scenario, design, fleet, cid))
    _check_shares(record, configs, fleet, cid)
    return Mission(
        path=path,
        name=str(getattr(scenario, "name", path.stem)),
        duration_s=float(scenario.duration_s),
        record=record,
        configs=configs,
        config_id=cid,
        scenario=scenario,
        design=design,
    )


def configs_of_record(record: DesignRecord) -> dict[int, AgentConfig]:
    """The agents' configurations of a design record that names its config_id (a phase
    upload's: the scenario text with every phase, designed again exactly as it was)."""
    from swarm.formation.scenario import parse_scenario

    _load, design_formation, _record, make_agent_configs = _formation_core()
    if record.config_id is None:
        raise DesignError(f"design record of {record.scenario!r} names no configuration id")
    scenario = parse_scenario(record.scenario_toml)
    return dict(make_agent_configs(scenario, design_formation(scenario), record.fleet, record.config_id))


def _check_shares(record: DesignRecord, configs: dict[int, AgentConfig], fleet: str, cid: int) -> None:
    """The formation core's output is what the wire contract says (cheap, catches a mix-up)."""
    n = len(record.positions)
    if sorted(configs) != list(range(1, n + 1)):
        raise DesignError(
            f"configurations for agents {sorted(configs)} do not match the scenario's agents 1..{n}"
        )
    edges = edge_table(record)
    for agent_id, cfg in configs.items():
        if cfg.agent_id != agent_id or cfg.fleet != fleet or cfg.config_id != cid:
            raise DesignError(f"configuration of agent {agent_id} is addressed to agent"
                              f" {cfg.agent_id} of fleet {cfg.fleet!r} (config {cfg.config_id})")
        for edge in cfg.edges:
            tail_head = edges.get(edge.edge)
            if tail_head is None or agent_id not in (edge.tail, edge.head):
                raise DesignError(f"configuration of agent {agent_id} has edge {edge.edge}"
                                  f" ({edge.tail}->{edge.head}) that is not its own")
