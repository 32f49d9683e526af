"""Past one machine (issue 14): four hosts, each with its own `swarm router`, joined router to
router; the agents are clients of their host's router, the plant, recorder and ground station
live on host 1 and the agents are spread over all four hosts (network namespaces: tests/netns.py).

The fleet (8 agents, a generated minimally rigid formation at 20 Hz) converges as `swarm run`
judges it, and the report gives the state latency between agents on one host (one router) and
on two hosts (two routers): swarm.recording.timing.latency_by_host.
"""

from __future__ import annotations

import json
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from netns import Topology, unavailable_reason
from support import PY, REPO, Procs, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.netns]

HOSTS = ("h1", "h2", "h3", "h4")
N_AGENTS = 8
ROUTER_PORT = 7447
AGENT_PORT_BASE, PLANT_PORT_BASE = 14540, 14580
DURATION_S = 25.0
CONVERGED_M = 0.1  # the launcher's default --converge-tol


def host_of(agent_id: int) -> str:
    """Agents 1..8 over h1..h4 two by two (1 and 2 on h1, 3 and 4 on h2, ...): the edges 1-2,
    3-4 and 7-8 are same-host pairs, the other ten cross hosts."""
    return HOSTS[(agent_id - 1) // 2]


@pytest.fixture
def netns_ok() -> None:
    reason = unavailable_reason()
    if reason:
        pytest.skip(reason)


@pytest.fixture(autouse=True)
def _sigterm_cleans_up() -> Iterator[None]:
    """A SIGTERM (e.g. from `timeout`) becomes an interrupt, so the namespaces are removed."""

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _scenario(path: Path) -> Path:
    from swarm.formation.scenario import henneberg_scenario_toml, parse_scenario

    text = henneberg_scenario_toml(
        N_AGENTS, 2, 1, name="multihost-8", description="8 agents over 4 hosts",
        duration_s=DURATION_S, gain=3.0, angular_velocity_rad_s=0.05, perturbation_m=0.5,
        initial_seed=1, rate_hz=20.0,
    )
    parse_scenario(text)  # the sampled-loop check accepts it
    path.write_text(text)
    return path


def commands(fleet: str, scenario: Path, mcap: Path) -> dict[str, tuple[str, list[str]]]:
    """name -> (host, argv): the multi-host launch (README: which command on which host)."""
    def client(host: str) -> list[str]:
        return ["--zenoh-mode", "client", "--connect", f"tcp/{host}:{ROUTER_PORT}", "--no-scouting"]

    out: dict[str, tuple[str, list[str]]] = {}
    for k, host in enumerate(HOSTS):
        argv = [PY, "-m", "swarm", "router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}", "--no-scouting"]
        for other in HOSTS[:k]:  # every pair of routers joined once
            argv += ["--connect", f"tcp/{other}:{ROUTER_PORT}"]
        out[f"router_{host}"] = (host, argv)
    out["recorder"] = ("h1", [PY, "-m", "swarm", "record", "--fleet", fleet, "--out", str(mcap),
                              "--scenario", str(scenario), *client("h1")])
    out["plant"] = ("h1", [PY, "-m", "sitl_plant", "--vehicles", str(N_AGENTS), "--fleet", fleet,
                           "--scenario", str(scenario), "--gcs-port", "0", "--host", "agent{id}",
                           "--agent-port-base", str(AGENT_PORT_BASE),
                           "--plant-port-base", str(PLANT_PORT_BASE), *client("h1")])
    for i in range(1, N_AGENTS + 1):
        host = host_of(i)
        out[f"agent{i}"] = (host, [
            PY, "-m", "agent_proc", "--fleet", fleet, "--id", str(i),
            "--agent-port-base", str(AGENT_PORT_BASE),
            "--mavlink-out", f"plant:{PLANT_PORT_BASE + i - 1}", *client(host),
        ])
    out["ground"] = ("h1", [PY, "-m", "ground_station", "run", str(scenario), "--fleet", fleet,
                            "--duration", f"{DURATION_S:g}", "--wait-agents", "90", *client("h1")])
    return out


def test_four_hosts_with_a_router_each(netns_ok, procs: Procs, fleet: str, tmp_path: Path):
    from swarm.recording.report import convergence_failure
    from swarm.recording.timing import latency_by_host

    mcap = tmp_path / "run.mcap"
    cmds = commands(fleet, _scenario(tmp_path / "multihost.toml"), mcap)
    with Topology(list(HOSTS)) as topo:
        try:
            # The plant reaches agent i at the address of its host; every host finds the plant.
            for i in range(1, N_AGENTS + 1):
                topo["h1"].hosts[f"agent{i}"] = topo[host_of(i)].address
            for host in HOSTS:
                topo[host].hosts["plant"] = topo["h1"].address
            topo.write_hosts()
            running = {}

            def start(name: str, ready: str | None) -> None:
                host, argv = cmds[name]
                running[name] = procs.start(name, topo[host].wrap(argv))
                if ready is not None:
                    wait_for(lambda: _ready(procs, running[name], name, ready), 90, f"{name}: {ready!r}", 0.1)

            for host in HOSTS:
                start(f"router_{host}", "listening on")
            start("recorder", "recording ")
            start("plant", "PLANT_READY")
            for i in range(1, N_AGENTS + 1):
                start(f"agent{i}", None)
            for i in range(1, N_AGENTS + 1):
                wait_for(lambda n=f"agent{i}": _ready(procs, running[n], n, "connected on"), 120,
                         f"agent{i} to reach its vehicle", 0.2)
            start("ground", None)
            wait_for(lambda: running["ground"].poll() is not None, DURATION_S + 180,
                     "the ground station's run", poll_s=0.5)
            assert running["ground"].returncode == 0, procs.log("ground")[-3000:]
            order = [f"agent{i}" for i in range(N_AGENTS, 0, -1)] + ["plant", "recorder"]
            order += [f"router_{h}" for h in HOSTS]
            codes = {name: procs.stop(running[name], grace_s=15) for name in order}
        finally:
            procs.close()
    assert all(code == 0 for name, code in codes.items() if not name.startswith("router")), codes

    report_proc = subprocess.run(
        [PY, "-m", "swarm", "report", str(mcap), "--json"], capture_output=True, text=True,
        timeout=180, cwd=REPO,
    )
    assert report_proc.returncode == 0, report_proc.stderr
    report = json.loads(report_proc.stdout)
    assert report["agents"] == N_AGENTS
    form = report["formation"]
    latency = latency_by_host(mcap, {i: host_of(i) for i in range(1, N_AGENTS + 1)})
    print(f"\nmultihost: steady-state max |e| {form['steady_state_max_abs_error_m']} m, stalls"
          f" {form.get('machine_stalls')}, state latency same host {latency['same_host']},"
          f" cross host {latency['cross_host']}")
    (tmp_path / "latency_by_host.json").write_text(json.dumps(latency))
    assert latency["cross_host"]["n"] > 100
    assert not convergence_failure(form, CONVERGED_M), (convergence_failure(form, CONVERGED_M), form)


def _ready(procs: Procs, proc, name: str, text: str) -> bool:
    if proc.poll() is not None:
        raise AssertionError(f"{name} exited with {proc.returncode}:\n{procs.log(name)[-3000:]}")
    return text in procs.log(name)
