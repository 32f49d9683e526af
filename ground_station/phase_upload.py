"""`swarm-ground phase --fleet F --at S FILE`: a new phase for a fleet in flight.

The mission comes from the running ground station (swarm.net.mission: the newest design, with
every phase uploaded so far), or from --scenario. The phase is appended to it and the whole
mission is validated and designed again (swarm.formation.phases: rigidity of the new shape and
along its morph, incident directions, scaling, sampled-loop stability); then, only if the switch
is more than --margin seconds ahead of the fleet's mission time, every agent gets its new
configuration (the same one plus the phase, a new config id), and each agent checks again that
the phase is not too late for it (swarm.formation.phase_law.update_problem). Every agent must ack
before the switch; if one refuses or does not answer, the agents that took it get their previous
configuration back. A refusal names the reason, and the fleet flies on unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import msgspec

from ground_station.mission import new_config_id
from ground_station.results import EXIT_OK, GroundError, NoAgents, id_list
from swarm.clock import NS_PER_S
from swarm.errors import SwarmError
from swarm.net.mission import query_mission

if TYPE_CHECKING:
    from ground_station.app import GroundOptions, _Out
    from ground_station.station import GroundStation

__all__ = ["PhaseRefused", "upload_phase"]


class PhaseRefused(GroundError):
    """The phase was refused (invalid, too late, or not acked by every agent): nothing changed."""


def _refuse(why: str) -> PhaseRefused:
    return PhaseRefused(f"phase refused: {why}; the fleet flies on unchanged")


def upload_phase(station: GroundStation, opts: GroundOptions, io: _Out) -> int:
    from swarm.formation.design import design_formation
    from swarm.formation.phases import parse_phase_file, phase_toml
    from swarm.formation.plan import make_agent_configs, make_design_record
    from swarm.formation.scenario import parse_scenario

    assert opts.phase_file is not None
    path = Path(opts.phase_file)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise GroundError(f"{path}: cannot read the phase: {exc.strerror}") from None
    record = query_mission(station.session, station.fleet, min(opts.wait_agents_s, 3.0))
    if record is not None and record.scenario_toml:
        base_toml, source = record.scenario_toml, "the ground station's mission"
    elif opts.scenario is not None:
        base_toml, source = Path(opts.scenario).read_text(encoding="utf-8"), str(opts.scenario)
    else:
        raise GroundError(
            f"no ground station of fleet {station.fleet!r} serves its mission: give --scenario"
            " SCENARIO (the scenario the fleet flies, with the phases already uploaded)"
        )
    try:
        table = parse_phase_file(text, opts.at_s, where=str(path))
        at_s = float(table["at_s"])
        old = parse_scenario(base_toml)
        new_toml = base_toml + phase_toml(table)
        scenario = parse_scenario(new_toml)
        design = design_formation(scenario)
        old_design = design_formation(old)
    except SwarmError as exc:
        raise _refuse(str(exc)) from None
    found = station.discover_agents(opts.wait_agents_s)
    ids = tuple(range(1, scenario.n_agents + 1))
    if not found:
        raise NoAgents(station.fleet, opts.wait_agents_s)
    if missing := sorted(set(ids) - found):
        raise _refuse(f"agents {id_list(missing)} are not alive")
    statuses = {}
    for _ in range(40):
        statuses = {a: st for a, (st, _ns) in station.statuses().items() if a in ids}
        if len(statuses) == len(ids):
            break
        station.stop_event.wait(0.05)
    t0 = station.mission_t0_ns(ids)
    if t0 is None:
        raise _refuse("the fleet is not in a mission (no agent reports a mission t0): upload a scenario with [[phases]] instead")
    configs_now = {st.config_id for st in statuses.values()}
    mission_s = (station.clock.now_ns() - t0) / NS_PER_S
    if at_s <= mission_s + opts.margin_s:
        raise _refuse(
            f"too late: the switch at t = {at_s:g} s is not more than {opts.margin_s:g} s ahead"
            f" of the fleet's mission time t = {mission_s:.3f} s"
        )
    cid = new_config_id()
    configs = make_agent_configs(scenario, design, station.fleet, cid)
    report = station.upload(configs)
    if not report.ok:
        taken = [r.agent_id for r in report.results if r.ok]
        if taken and len(configs_now) == 1 and None not in configs_now:
            back = make_agent_configs(old, old_design, station.fleet, int(next(iter(configs_now))))
            station.upload({a: back[a] for a in taken})
        raise _refuse(f"not every agent took it ({report.reason()}); agents {id_list(taken) or '-'} got their previous configuration back")
    ahead_s = at_s - (station.clock.now_ns() - t0) / NS_PER_S
    record = make_design_record(scenario, design, station.fleet)
    station.publish_design(msgspec.structs.replace(record, config_id=cid))
    io.table(f"phase {len(scenario.phases)} at t = {at_s:g} s, config {cid} ({source} + {path.name})", report.table())
    io.say(f"phase {len(scenario.phases)} acked by agents {id_list(ids)} {ahead_s:.3f} s before its switch at t = {at_s:g} s")
    return EXIT_OK
