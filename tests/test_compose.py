"""docker-compose.yml: statically (every service command against the project's own argument
parsers, the topology against the design) and for real under podman (scripts/compose_test.py,
the script of `make compose-test`, with docker-compose.local-router.yml standing in for the
eclipse/zenoh image this machine cannot pull)."""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import msgspec
import pytest
import yaml
from support import compose_prepared

from agent_proc.__main__ import build_parser as agent_parser
from ground_station.__main__ import build_parser as ground_parser
from sitl_plant.__main__ import build_parser as plant_parser
from swarm.commands.record import build_parser as recorder_parser
from swarm.commands.router import build_parser as router_parser
from swarm.formation.scenario import load_scenario
from swarm.messages import AgentStatus, ControlReport, TruthFrame
from swarm.recording.mcap_io import ReadState, iter_messages

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "compose_test.py"
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
OVERRIDE = yaml.safe_load((REPO / "docker-compose.local-router.yml").read_text())


def _parser_for(command: list[str] | str) -> tuple[argparse.ArgumentParser, list[str]]:
    if isinstance(command, str):
        command = shlex.split(command)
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


def test_the_override_puts_swarm_router_in_the_router_service_only():
    assert set(OVERRIDE["services"]) == {"router"}
    router = OVERRIDE["services"]["router"]
    assert router["image"] == COMPOSE["x-swarm"]["image"]
    parser, argv = _parser_for(router["command"])
    args = _strict(parser).parse_args(argv)
    assert args.listen == ["tcp/0.0.0.0:7447"] and args.no_scouting
    # Strings on both sides: podman-compose 1.0.3 appends an override's list to the base list.
    assert isinstance(SERVICES["router"]["command"], str) and isinstance(router["command"], str)
    assert "stand-in" in (REPO / "docker-compose.local-router.yml").read_text()


def test_swarm_services_wait_for_the_router_through_the_entry_point():
    for name in SWARM_SERVICES:
        assert SERVICES[name]["environment"]["SWARM_WAIT_FOR"] == "router:7447", name
    assert 'ENTRYPOINT ["python", "/usr/local/bin/swarm-entrypoint"]' in (REPO / "Dockerfile").read_text()


def _docker_compose() -> str:
    """Debian's docker-compose (1.29, the real parser of the file format), installed with
    apt-get when missing and this is root, as `make compose-test` installs podman."""
    found = shutil.which("docker-compose")
    if found is None and os.geteuid() == 0 and shutil.which("apt-get"):
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        cmd = ["apt-get", "install", "-y", "-qq", "--no-install-recommends", "docker-compose"]
        if subprocess.run(cmd, capture_output=True, env=env, timeout=600).returncode != 0:
            subprocess.run(["apt-get", "update", "-qq"], capture_output=True, env=env, timeout=600)
            subprocess.run(cmd, capture_output=True, env=env, timeout=600, check=True)
        found = shutil.which("docker-compose")
    if found is None:
        pytest.skip("Debian's docker-compose is not installed and cannot be (not root, or no apt-get)")
    return found


def test_docker_compose_config_accepts_the_file():
    proc = subprocess.run([_docker_compose(), "-f", "docker-compose.yml", "config", "-q"], cwd=REPO,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


# --- for real, under podman ----------------------------------------------------------------------

NS = 1_000_000_000
STILL_M_S = 0.05  # as tests/test_faults.py: horizontal speed under which a vehicle holds


def _can_run_containers() -> str:
    if shutil.which("podman") and shutil.which("podman-compose"):
        return ""
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return "podman/podman-compose missing and no root apt-get to install them"
    return ""


needs_podman = pytest.mark.skipif(bool(_can_run_containers()), reason=_can_run_containers() or "-")


def _compose_test(out: Path, *extra: str) -> tuple[int, str]:
    compose_prepared()  # the engine and images, built in the background since the suite began
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), *extra], cwd=REPO,
                          capture_output=True, text=True, timeout=1500)
    log = proc.stdout + proc.stderr
    print("\n".join(line for line in log.splitlines() if line.startswith("[compose-test")))
    return proc.returncode, log


def test_the_kill_instant_comes_from_the_logs_timestamps_not_from_when_a_line_is_read():
    """scripts/compose_test.py kills an agent at the mission time t0 + at_s, with t0 from podman's
    timestamps of the ground station's summary lines (podman 4.3's k8s-file output: a partial
    line's newline comes after the next stamp), however late the follower reads them."""
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import compose_test
    finally:
        sys.path.remove(str(REPO / "scripts"))
    log = (b"2026-12-22T10:53:30.5Z design ok\n"
           b"2026-12-22T10:53:47.249927610Z t 1.1/20 s | agents: 4 running2026-12-22T10:53:47.25Z \n"
           b"2026-12-22T10:53:48.300000000Z t 2.1/20 s | agents: 4 running\n")
    epoch = 1_797_936_826  # 2026-12-22T10:53:46Z
    assert compose_test.mission_t0_from_log(log) == pytest.approx(epoch + 0.2, abs=1e-6)  # the latest line
    assert compose_test.mission_t0_from_log(log[:-40]) == pytest.approx(epoch + 0.149927610, abs=1e-6)
    assert compose_test.mission_t0_from_log(b"2026-12-22T10:53:30.5Z design ok\n") is None


@pytest.mark.slow
@pytest.mark.timeout(1800)
@needs_podman
def test_the_paper_square_flies_in_containers_and_down_leaves_nothing(tmp_path):
    code, log = _compose_test(tmp_path)
    notes = json.loads((tmp_path / "compose.json").read_text())
    assert code == 0, log[-4000:]
    assert notes["converged"] and notes["ground_exit"] == 0
    # Every process stopped on SIGTERM (137 would be a SIGKILL after the 10 s timeout).
    assert set(notes["exit_codes"].values()) == {"0"}, notes["exit_codes"]
    # Two parallel stops (fleet, router) and the removal; a SIGKILLed straggler alone costs 10 s.
    assert notes["down_s"] < 25
    assert "left behind: 0 containers, networks none" in log


def _decode(path: Path) -> tuple[ReadState, list[ControlReport], list[AgentStatus], list[TruthFrame]]:
    state = ReadState()
    controls, statuses, truth = [], [], []
    for topic, _log_ns, _pub_ns, data in iter_messages(path, state=state):
        if topic.endswith("/control"):
            controls.append(msgspec.json.decode(data, type=ControlReport))
        elif topic.endswith("/status"):
            statuses.append(msgspec.json.decode(data, type=AgentStatus))
        elif topic.endswith("/plant/truth"):
            truth.append(msgspec.json.decode(data, type=TruthFrame))
    return state, controls, statuses, sorted(truth, key=lambda f: f.stamp_ns)


def _speed(frame: TruthFrame, vehicle: int) -> float:
    v = next(v for v in frame.vehicles if v.id == vehicle)
    return math.hypot(v.velocity[0], v.velocity[1])


@pytest.mark.slow
@pytest.mark.timeout(1800)
@needs_podman
def test_podman_kill_of_an_agent_makes_its_neighbours_hold_and_run_mcap_survives(tmp_path):
    """As tests/test_faults.py's SIGKILL of agent 2, with `podman kill` of its container."""
    victim = 2
    code, log = _compose_test(tmp_path, "--kill-agent", str(victim), "--kill-at-s", "10", "--hold-s", "3")
    assert code == 0, log[-4000:]
    notes = json.loads((tmp_path / "compose.json").read_text())
    # The agent died between kill_ns (before `podman kill`) and killed_ns (after it returned: a
    # podman call on a loaded machine takes a few hundred ms; S10 saw a report of agent 2 0.1 s
    # past kill_ns). The bounds below are on a loaded machine in real time: generous.
    kill_ns, killed_ns = notes["kill_ns"], notes["killed_ns"]
    # The recorder's volume held a complete, readable file (the recorder finished it on SIGTERM).
    state, controls, statuses, truth = _decode(tmp_path / "run.mcap")
    assert state.complete and not state.truncated, state
    scenario = load_scenario(REPO / "scenarios" / "paper_square.toml")
    edges = [tuple(e) for e in tomllib.loads((REPO / "scenarios" / "paper_square.toml").read_text())["formation"]["edges"]]
    neighbours = sorted({a for e in edges for a in e if victim in e} - {victim})
    others = sorted(set(range(1, scenario.n_agents + 1)) - {victim, *neighbours})
    assert neighbours == [1, 3] and others == [4]
    # The fleet flew on after the kill (the truth went on to the recorder through the router).
    # It once stopped within 0.7 s of the kill (2026-12-17, one of two clean-clone runs; this
    # test then took it for the router stall of tests/test_router_stall.py and expected it). That
    # stall needed the agent's one-worker runtime in the router, which the router's container
    # never had; whatever it was, it now fails this test.
    assert truth[-1].stamp_ns - kill_ns > 2 * NS, (truth[-1].stamp_ns - kill_ns) / NS
    # The dead agent says nothing more.
    assert not [r for r in controls if r.agent_id == victim and r.stamp_ns > killed_ns + NS // 20]
    for nb in neighbours:
        mine = sorted((r for r in controls if r.agent_id == nb and r.stamp_ns >= kill_ns), key=lambda r: r.stamp_ns)
        first = next((r for r in mine if r.holding and victim in r.stale_neighbours), None)
        assert first is not None, f"agent {nb} never held for its dead neighbour {victim}"
        print(f"agent {nb} held {(first.stamp_ns - kill_ns) / NS:.3f} s after the kill: {first.hold_reason}")
        assert first.stamp_ns - killed_ns < NS
        assert f"neighbour {victim} not alive" in first.hold_reason
        span = [r for r in mine if r.stamp_ns >= first.stamp_ns]
        assert span and all(r.holding and victim in r.stale_neighbours for r in span)
        # The fleet pause coasts with the victim's vehicle until its failsafe, then holds.
        coast_end = max((r.stamp_ns for r in span if r.coast_body_m_s is not None), default=first.stamp_ns)
        assert coast_end - killed_ns <= NS  # the victim's vehicle's setpoint-loss time (0.5 s) after its death
        assert all(r.command_body_m_s[:2] == [0.0, 0.0] for r in span if r.stamp_ns > coast_end)
        held = [s for s in statuses if s.agent_id == nb and s.stamp_ns >= kill_ns]
        assert any(s.state == "holding" and victim in s.stale_neighbours for s in held), held
        assert max(_speed(f, nb) for f in truth if f.stamp_ns >= coast_end + NS // 10) < STILL_M_S
    # The law is local: agent 4 does not neighbour the dead agent and never counts it stale.
    assert all(victim not in r.stale_neighbours for r in controls if r.agent_id in others)
    # The dead agent's vehicle stopped by itself (the plant's offboard-loss failsafe).
    still = [f for f in truth if f.stamp_ns >= killed_ns + 8 * NS // 10]
    assert still and max(_speed(f, victim) for f in still) < STILL_M_S
    assert notes["exit_codes"][f"agent{victim}"] == "137"
    assert "left behind: 0 containers, networks none" in log
