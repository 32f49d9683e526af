"""Every Zenoh key expression of the project, built here and nowhere else.

Layout (docs/design.md):
    swarm/<fleet>/agent/<id>/state        navigation state
    swarm/<fleet>/agent/<id>/control      control report
    swarm/<fleet>/agent/<id>/status       lifecycle status
    swarm/<fleet>/agent/<id>/ack          acknowledgement of fleet commands
    swarm/<fleet>/agent/<id>/pause        its part of the fleet-wide pause (PauseWish)
    swarm/<fleet>/agent/<id>/config       queryable: configuration upload
    swarm/<fleet>/agent/<id>/config/active   the configuration in force (published on accept)
    swarm/<fleet>/cmd                     fleet commands
    swarm/<fleet>/events                  fleet events: faults applied, processes died/respawned
    swarm/<fleet>/plant/gate              queryable of a lockstep plant: fault gates (swarm run)
    swarm/<fleet>/ground/design           the design record
    swarm/<fleet>/plant/truth             simulator ground truth
    swarm/<fleet>/viz/scene, viz/poses    Foxglove extras written by the recorder (not on the wire)
    swarm/<fleet>/alive/<role>/<id>       liveliness tokens
"""

from __future__ import annotations

import re

from swarm.errors import TransportError

__all__ = [
    "validate_fleet",
    "fleet_root",
    "fleet_all",
    "sim_clock",
    "agent_state",
    "agent_control",
    "agent_status",
    "agent_ack",
    "agent_pause",
    "all_agent_pauses",
    "agent_config",
    "agent_config_active",
    "all_agent_states",
    "all_agent_acks",
    "all_agent_status",
    "all_agent_controls",
    "agent_all",
    "fleet_cmd",
    "fleet_events",
    "plant_gate",
    "ground_design",
    "ground_mission",
    "ground_all",
    "plant_truth",
    "plant_all",
    "viz_any_fleet",
    "viz_scene",
    "viz_poses",
    "alive",
    "alive_role",
    "alive_all",
    "parse_agent_id",
    "parse_alive",
]

_FLEET_RE = re.compile(r"^[A-Za-z0-9_\-]+$")
ROOT = "swarm"


def validate_fleet(fleet: str) -> str:
    """Fleet names are one key chunk: letters, digits, '_' and '-' only."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise TransportError(f"fleet name {fleet!r} is invalid: use letters, digits, '_' or '-'")
    return fleet


def fleet_root(fleet: str) -> str:
    return f"{ROOT}/{validate_fleet(fleet)}"


def fleet_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/**"


def _agent(fleet: str, agent_id: int | str) -> str:
    return f"{fleet_root(fleet)}/agent/{agent_id}"


def agent_state(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/state"


def agent_control(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/control"


def agent_status(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/status"


def agent_ack(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/ack"


def agent_pause(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/pause"


def all_agent_pauses(fleet: str) -> str:
    return f"{_agent(fleet, '*')}/pause"


def agent_config(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/config"


def agent_config_active(fleet: str, agent_id: int) -> str:
    return f"{_agent(fleet, agent_id)}/config/active"


def all_agent_states(fleet: str) -> str:
    return f"{_agent(fleet, '*')}/state"


def all_agent_acks(fleet: str) -> str:
    return f"{_agent(fleet, '*')}/ack"


def all_agent_status(fleet: str) -> str:
    return f"{_agent(fleet, '*')}/status"


def all_agent_controls(fleet: str) -> str:
    return f"{_agent(fleet, '*')}/control"


def fleet_cmd(fleet: str) -> str:
    return f"{fleet_root(fleet)}/cmd"


def fleet_events(fleet: str) -> str:
    """Fleet events (messages.FleetEvent): faults applied, processes that died or came back."""
    return f"{fleet_root(fleet)}/events"


def ground_design(fleet: str) -> str:
    return f"{fleet_root(fleet)}/ground/design"


def ground_mission(fleet: str) -> str:
    """Queryable of a running ground station: the mission it flies (the newest DesignRecord)."""
    return f"{fleet_root(fleet)}/ground/mission"


def plant_truth(fleet: str) -> str:
    return f"{fleet_root(fleet)}/plant/truth"


def plant_gate(fleet: str) -> str:
    """Queryable of a lockstep plant: arm and release fault gates (messages.LockstepGate)."""
    return f"{fleet_root(fleet)}/plant/gate"


def sim_clock(fleet: str) -> str:
    """A lockstep plant's simulated time (messages.ClockSample)."""
    return f"{fleet_root(fleet)}/clock"


def ground_all(fleet: str) -> str:
    """Everything the ground station publishes (the design, ...)."""
    return f"{fleet_root(fleet)}/ground/**"


def plant_all(fleet: str) -> str:
    """Everything the plant publishes (the truth, ...)."""
    return f"{fleet_root(fleet)}/plant/**"


def agent_all(fleet: str, agent_id: int | str) -> str:
    """Everything agent <id> publishes (state, control, status, ack, config/active)."""
    return f"{_agent(fleet, agent_id)}/**"


def viz_any_fleet() -> str:
    """The Foxglove extras of every fleet in a recording (swarm/*/viz/**)."""
    return f"{ROOT}/*/viz/**"


def viz_scene(fleet: str) -> str:
    return f"{fleet_root(fleet)}/viz/scene"


def viz_poses(fleet: str) -> str:
    return f"{fleet_root(fleet)}/viz/poses"


def alive(fleet: str, role: str, ident: int | str) -> str:
    return f"{fleet_root(fleet)}/alive/{role}/{ident}"


def alive_role(fleet: str, role: str) -> str:
    return f"{fleet_root(fleet)}/alive/{role}/*"


def alive_all(fleet: str) -> str:
    return f"{fleet_root(fleet)}/alive/**"


def parse_agent_id(key: str) -> int | None:
    """The agent id in swarm/<fleet>/agent/<id>/..., or None if the key is not an agent key."""
    parts = str(key).split("/")
    if len(parts) >= 4 and parts[0] == ROOT and parts[2] == "agent":
        try:
            return int(parts[3])
        except ValueError:
            return None
    return None


def parse_alive(key: str) -> tuple[str, str] | None:
    """(role, id) of a liveliness key swarm/<fleet>/alive/<role>/<id>, else None."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "alive":
        return parts[3], parts[4]
    return None
