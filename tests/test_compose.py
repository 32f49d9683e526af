"""docker-compose.yml, statically: there is no Docker engine here, so every service command is
checked against the project's own argument parsers, and the topology against the design."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import pytest
import yaml
from support import REPO

from agent_proc.__main__ import build_parser as agent_parser
from ground_station.__main__ import build_parser as ground_parser
from sitl_plant.__main__ import build_parser as plant_parser
from swarm.commands.record import build_parser as recorder_parser
from swarm.commands.router import build_parser as router_parser
from swarm.formation.scenario import load_scenario

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]


def _parser_for(command: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    assert command[:2] == ["python", "-m"], command
    module, rest = command[2], command[3:]
    if module == "swarm":
        sub, rest = rest[0], rest[1:]
        return {"record": recorder_parser, "router": router_parser}[sub](), rest
    return {
        "sitl_plant": plant_parser,
        "agent_proc": agent_parser,
        "ground_station": ground_parser,
    }[module](), rest


class _Refused(Exception):
    pass


def _strict(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    def error(message: str):
        raise _Refused(message)

    parser.error = error  # type: ignore[method-assign]
    for action in parser._subparsers._group_actions if parser._subparsers else []:
        for sub in action.choices.values():
            sub.error = error  # type: ignore[method-assign]
    return parser


SWARM_SERVICES = [name for name, svc in SERVICES.items() if name != "router"]


@pytest.mark.parametrize("name", SWARM_SERVICES)
def test_every_command_parses_with_the_projects_own_parser(name):
    parser, argv = _parser_for(SERVICES[name]["command"])
    args = _strict(parser).parse_args(argv)
    assert args.zenoh_mode == "client" and args.connect == ["tcp/router:7447"] and args.no_scouting


def test_a_wrong_flag_would_be_caught():
    parser, argv = _parser_for(SERVICES["agent1"]["command"])
    with pytest.raises(_Refused):
        _strict(parser).parse_args(argv + ["--no-such-flag"])


def test_topology_matches_the_paper_square():
    scenario_path = REPO / "scenarios" / "paper_square.toml"
    n = load_scenario(scenario_path).n_agents
    agents = sorted(name for name in SERVICES if name.startswith("agent"))
    assert agents == [f"agent{i}" for i in range(1, n + 1)]
    for i in range(1, n + 1):
        args = _strict(agent_parser()).parse_args(SERVICES[f"agent{i}"]["command"][3:])
        assert args.agent_id == i
        # vehicle i listens on 14580 + i - 1 in the plant container (PX4 convention)
        assert args.mavlink_out == f"plant:{14580 + i - 1}"
    plant = _strict(plant_parser()).parse_args(SERVICES["plant"]["command"][3:])
    assert plant.vehicles == n and plant.host == "agent{id}"
    ground = _strict(ground_parser()).parse_args(SERVICES["ground"]["command"][3:])
    assert set(SERVICES["ground"]["depends_on"]) >= {"router", "recorder", "plant", *agents}
    fleets = {plant.fleet, ground.fleet}
    for name in agents:
        fleets.add(_strict(agent_parser()).parse_args(SERVICES[name]["command"][3:]).fleet)
    assert len(fleets) == 1
    rec = _strict(recorder_parser()).parse_args(SERVICES["recorder"]["command"][4:])
    assert str(rec.out).startswith("/runs/") and "runs:/runs" in SERVICES["recorder"]["volumes"]
    assert Path(REPO, SERVICES["plant"]["command"][SERVICES["plant"]["command"].index("--scenario") + 1]).exists()


def test_router_image_matches_the_python_zenoh_version():
    from importlib.metadata import version

    image = SERVICES["router"]["image"]
    assert image == f"eclipse/zenoh:{version('eclipse-zenoh')}"


def test_dockerfile_installs_the_project_and_copies_every_package():
    text = (REPO / "Dockerfile").read_text()
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    for package in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]:
        assert f"COPY {package.rstrip('*')} " in text
    assert "pip install" in text and "COPY scenarios" in text
