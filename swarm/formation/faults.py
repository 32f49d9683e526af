"""A scenario's [[faults]]: process faults as data, run by `swarm run` (pure: no I/O, no clock).

    [[faults]]
    at_s = 8.0           # mission time (seconds after the common t0)
    agent = 2            # the agent id (1..n)
    action = "kill"      # kill | stop | cont | restart | isolate | rejoin

What each action does to the agent's process (its whole process group):
    kill      SIGKILL
    stop      SIGSTOP (hung: it neither ticks nor publishes; its lease runs out after 1 s)
    cont      SIGCONT (after a stop)
    restart   SIGKILL if it is still alive, then a new process of the same agent at once
    isolate   SIGUSR1: the agent closes its Zenoh session (its traffic is cut both ways, its
              liveliness token goes) and keeps commanding its vehicle (agent_proc.isolation)
    rejoin    SIGUSR2 (after an isolate): a new session, every endpoint declared again

Checked when the scenario is loaded, before anything starts (errors name `faults[i].key`):
the keys and their types, at_s finite, >= 0 and before duration_s, entries in time order, the
agent id, and each agent's sequence of actions: a stop only of a running process, a cont only
after a stop, a kill only of a live process (`swarm run --respawn` brings a killed agent back
by itself; the scenario is judged without it), an isolate only of a running process that is not
isolated, a rejoin only of an isolated one (a kill or a restart ends an isolation: the new
process is not isolated).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import msgspec

from swarm.errors import ScenarioError

if TYPE_CHECKING:
    from swarm.formation.scenario import Scenario

__all__ = ["Fault", "ACTIONS", "attach_faults", "parse_faults"]

ACTIONS = ("kill", "stop", "cont", "restart", "isolate", "rejoin")


class _FaultFile(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    at_s: float
    agent: int
    action: str


@dataclass(frozen=True)
class Fault:
    """One fault: `action` on agent `agent`'s process at mission time `at_s`."""

    index: int  # its place in the file's [[faults]] (0-based), for messages
    at_s: float
    agent: int
    action: Literal["kill", "stop", "cont", "restart", "isolate", "rejoin"]

    @property
    def label(self) -> str:
        return f"{self.action} agent {self.agent} at t = {self.at_s:g} s"


def parse_faults(raw: list[dict[str, Any]], n_agents: int, duration_s: float) -> tuple[Fault, ...]:
    """Validate the [[faults]] tables; ScenarioError names `faults[i].key` and the value."""
    from swarm.formation.scenario import _decode_error

    faults: list[Fault] = []
    # What each agent's process is doing after the faults so far, in file (= time) order.
    state = {i: "running" for i in range(1, n_agents + 1)}
    isolated: set[int] = set()  # cut off from Zenoh by an isolate, not rejoined yet
    prev_at = -math.inf
    for i, table in enumerate(raw):
        key = f"faults[{i}]"
        try:
            entry = msgspec.convert(table, _FaultFile)
        except msgspec.ValidationError as exc:
            raise _decode_error(exc, prefix=f".{key}") from None
        if entry.action not in ACTIONS:
            raise ScenarioError(f"{key}.action = {entry.action!r}: expected one of {', '.join(ACTIONS)}")
        at = float(entry.at_s)
        if not math.isfinite(at):
            raise ScenarioError(f"{key}.at_s = {entry.at_s}: not a finite number")
        if not 0.0 <= at < duration_s:
            raise ScenarioError(f"{key}.at_s = {at:g}: must lie in [0, duration_s = {duration_s:g}) s of mission time")
        if at < prev_at:
            raise ScenarioError(
                f"{key}.at_s = {at:g}: before faults[{i - 1}].at_s = {prev_at:g}; list the faults in time order"
            )
        if not 1 <= entry.agent <= n_agents:
            raise ScenarioError(f"{key}.agent = {entry.agent}: no such agent (ids 1..{n_agents})")
        now = state[entry.agent]
        problem = {
            ("isolate", "stopped"): "stopped (isolate a running process)",
            ("isolate", "dead"): "its process is dead (killed before)",
            ("rejoin", "stopped"): "stopped (cont it first)",
            ("rejoin", "dead"): "its process is dead (killed before; the new process is not isolated)",
            ("stop", "stopped"): "already stopped",
            ("stop", "dead"): "its process is dead (killed before)",
            ("cont", "running"): "not stopped (a cont follows a stop)",
            ("cont", "dead"): "its process is dead (killed before)",
            ("kill", "dead"): "already dead (killed before; restart starts it again)",
        }.get((entry.action, now))
        if not problem and entry.action == "isolate" and entry.agent in isolated:
            problem = "already isolated (a rejoin comes first)"
        if not problem and entry.action == "rejoin" and entry.agent not in isolated:
            problem = "not isolated (a rejoin follows an isolate of the same agent)"
        if problem:
            raise ScenarioError(f"{key}.action = {entry.action!r} on agent {entry.agent} at t = {at:g} s: {problem}")
        state[entry.agent] = {"kill": "dead", "stop": "stopped", "cont": "running", "restart": "running"}.get(
            entry.action, now
        )
        if entry.action == "isolate":
            isolated.add(entry.agent)
        elif entry.action in ("rejoin", "kill", "restart"):
            isolated.discard(entry.agent)
        prev_at = at
        faults.append(Fault(index=i, at_s=at, agent=entry.agent, action=entry.action))  # type: ignore[arg-type]
    return tuple(faults)


def attach_faults(scenario: Scenario, raw: list[dict[str, Any]]) -> Scenario:
    """The scenario with its [[faults]] validated."""
    return dataclasses.replace(scenario, faults=parse_faults(raw, scenario.n_agents, scenario.duration_s))
