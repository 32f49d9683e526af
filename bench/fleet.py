"""The fleet runner: one real multi-process run of a scenario, measured (not a test).

A run is the recorder, the SITL plant and one agent process per vehicle, started with the
exact command lines `swarm run` uses (swarm.commands.run.plan_commands), but without the
ground station's live monitor: the mission is driven by one-shot ground station commands
(`upload`, `start`, then `stop` after the duration), so nothing but the fleet itself runs
during the measurement. `orchestrate="launcher"` runs `swarm run` instead (monitor included).
Every process is a swarm.process child in its own session, stopped before run_fleet returns.

What a run yields (FleetRun): the report (swarm.recording.report.build_report), the
neighbour-state-to-setpoint latency (timing.control_latencies), the processes' CPU and memory
over the mission window (bench.sampler), startup time, the plant's counters and a failure text.

scenario_text makes the scenario of one configuration: the paper's square for 4 agents, else a
generated minimally rigid formation (Henneberg type-I), at the wanted rate and duration.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.common import PY, REPO
from bench.sampler import ProcessSampler
from swarm.process import ProcessGroup, stop_all

__all__ = [
    "FleetRun", "run_fleet", "scenario_text", "topology_zenoh", "TOPOLOGIES", "UPLOAD_ATTEMPTS",
    "WAIT_AGENTS_S",
]

# How the fleet's processes join Zenoh: peer = multicast scouting on lo (a full mesh); router =
# clients of one `swarm router`; peer-router = peers that connect to a router, no multicast.
TOPOLOGIES = ("peer", "router", "peer-router")

_GRACE_S = 10.0
UPLOAD_ATTEMPTS = 3
WAIT_AGENTS_S = 60.0


def _set_key(text: str, key: str, value: str) -> str:
    """Replace the one `key = ...` line of a TOML text (the bundled files have exactly one)."""
    pattern = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
    if len(pattern.findall(text)) != 1:
        raise ValueError(f"expected exactly one `{key} =` line in the scenario")
    return pattern.sub(f"{key} = {value}", text)


def scenario_text(
    n_agents: int,
    rate_hz: float,
    duration_s: float,
    *,
    formation: str = "auto",
    seed: int = 1,
    omega_rad_s: float = 0.05,
    perturbation_m: float = 0.5,
    gain: float = 5.0,
) -> str:
    """The scenario TOML of one configuration.

    formation "auto": the paper's square for 4 agents, else a Henneberg formation; "henneberg":
    always generated; a path: that file (n_agents must match) with rate and duration replaced.
    """
    from swarm.formation.scenario import bundled, henneberg_scenario_toml

    if formation == "auto" and n_agents == 4:
        formation = str(bundled("paper_square.toml"))
    if formation not in ("auto", "henneberg"):
        text = Path(formation).read_text()
        text = _set_key(text, "rate_hz", f"{float(rate_hz)!r}")
        return _set_key(text, "duration_s", f"{float(duration_s)!r}")
    return henneberg_scenario_toml(
        n_agents,
        2,
        seed,
        name=f"scale-{n_agents}",
        description=f"{n_agents} agents, minimally rigid (Henneberg seed {seed}), spinning",
        duration_s=float(duration_s),
        gain=gain,
        angular_velocity_rad_s=omega_rad_s,
        perturbation_m=perturbation_m,
        initial_seed=seed,
        rate_hz=float(rate_hz),
    )


@dataclass
class FleetRun:
    """What one run produced: the report, the process windows, timings, and a failure text."""

    fleet: str
    out: Path
    report: dict[str, Any] = field(default_factory=dict)
    window: dict[str, Any] = field(default_factory=dict)
    pss_mb: dict[str, float] = field(default_factory=dict)
    tcp_per_agent: dict[str, float] | None = None
    threads_per_agent: dict[str, float] | None = None
    latency: dict[str, Any] = field(default_factory=dict)
    startup_s: float | None = None  # first child started .. every agent alive
    agents_startup_s: float | None = None  # first agent started .. every agent alive
    running_s: float | None = None  # first agent started .. every agent acked the start (running)
    upload_attempts: int = 0
    wall_s: float = 0.0
    load_at_start: float = 0.0
    plant_counters: dict[str, Any] = field(default_factory=dict)
    agents_holding: int = 0
    agents_in_error: int = 0
    failure: str = ""


def topology_zenoh(topology: str, router_port: int) -> tuple[Any, str | None]:
    """(ZenohOptions of every process, the router endpoint or None) of a topology."""
    from swarm.net import transport

    if topology == "peer":
        return transport.ZenohOptions(), None
    endpoint = f"tcp/127.0.0.1:{router_port}"
    if topology == "router":
        return transport.ZenohOptions(mode="client", connect=(endpoint,), scouting=False), endpoint
    if topology == "peer-router":
        return transport.ZenohOptions(mode="peer", connect=(endpoint,), scouting=False), endpoint
    raise ValueError(f"topology {topology!r}: expected one of {', '.join(TOPOLOGIES)}")


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_port(children: ProcessGroup, port: int, timeout_s: float) -> None:
    import socket

    from swarm.errors import LaunchError

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        dead = _dead(children)
        if dead:
            raise LaunchError(dead)
        time.sleep(0.1)
    raise LaunchError(f"router: nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def _dead(children: ProcessGroup) -> str | None:
    """The first child (but a ground station command) that exited, with its log's last line."""
    for child in children.children:
        if child.poll() is not None and not child.name.startswith("ground"):
            tail = child.log().strip().splitlines()
            return f"{child.name} exited with code {child.returncode}: {tail[-1] if tail else ''}"
    return None


def _stop(children: ProcessGroup, prefixes: tuple[str, ...]) -> None:
    """Stop the children whose names start with one of prefixes, together (CONT, TERM, grace,
    KILL: swarm.process)."""
    stop_all([c for c in children.children if c.name.startswith(prefixes)], _GRACE_S)


def _wait_alive(
    children: ProcessGroup, fleet: str, role: str, ids: set[str] | None, timeout_s: float,
    zenoh_options: Any = None,
) -> None:
    from swarm.errors import LaunchError, TransportError
    from swarm.net import transport

    def check() -> None:
        dead = _dead(children)
        if dead:
            raise LaunchError(dead)

    # Not `with`: under a saturated CPU the close can time out (zenoh.ZError) after the wait
    # succeeded; that must not fail the run.
    session = transport.open_session(zenoh_options or transport.ZenohOptions())
    try:
        try:
            transport.wait_alive(session, fleet, role, ids, timeout_s, check, poll_s=0.1)
        except TransportError as exc:
            raise LaunchError(str(exc)) from exc
    finally:
        try:
            session.close()
        except Exception as exc:  # zenoh.ZError "close operation timed out" under load
            print(f"bench fleet: closing the liveliness session: {exc}", file=sys.stderr)


def _ground(children: ProcessGroup, name: str, argv: list[str], timeout_s: float) -> None:
    from swarm.errors import LaunchError

    proc = children.start(name, argv)
    try:
        code = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.signal(signal.SIGKILL)
        proc.wait(10)
        raise LaunchError(f"ground station `{name}` did not finish within {timeout_s:g} s") from None
    if code != 0:
        lines = proc.log().strip().splitlines()
        said = [line for line in lines if line.startswith("swarm-ground:")]
        last = (said or lines or [""])[-1]
        raise LaunchError(f"ground station `{name}` exited {code}: {last[:300]}")


def _direct(
    children: ProcessGroup,
    scenario_path: Path,
    n_agents: int,
    fleet: str,
    duration_s: float,
    out: Path,
    ports: tuple[int, int],
    startup_timeout_s: float,
    result: FleetRun,
    on_mid_mission: Callable[[], None] = lambda: None,
    topology: str = "peer",
    router_port: int = 0,
) -> None:
    """Recorder, plant, agents as `swarm run` starts them; the mission by one-shot ground
    commands (no monitor). Sets result.startup_s (first child to every agent alive) and
    result.upload_attempts."""
    from swarm.commands.run import RunPlan, plan_commands
    from swarm.errors import LaunchError

    zenoh_options, router_endpoint = topology_zenoh(topology, router_port or _free_tcp_port())
    plan = RunPlan(
        scenario=scenario_path,
        out=out,
        fleet=fleet,
        duration_s=duration_s,
        agents=list(range(1, n_agents + 1)),
        zenoh=zenoh_options,
        router_endpoint=router_endpoint,
        agent_port_base=ports[0],
        plant_port_base=ports[1],
    )
    by_name = {c.name: c for c in plan_commands(plan)}
    started = time.monotonic()
    if router_endpoint is not None:
        children.start("router", by_name["router"].argv)
        _wait_port(children, int(router_endpoint.rsplit(":", 1)[1]), 30)
    children.start("recorder", by_name["recorder"].argv)
    _wait_alive(children, fleet, "recorder", None, 60, zenoh_options)
    children.start("plant", by_name["plant"].argv)
    _wait_alive(children, fleet, "plant", None, 60, zenoh_options)
    launched = time.monotonic()
    for i in plan.agents:
        children.start(f"agent{i}", by_name[f"agent{i}"].argv)
    _wait_alive(children, fleet, "agent", {str(i) for i in plan.agents}, startup_timeout_s, zenoh_options)
    result.startup_s = time.monotonic() - started
    result.agents_startup_s = time.monotonic() - launched
    ground = [PY, "-m", "ground_station"]
    common = ["--fleet", fleet, "--timeout", "5", "--retries", "3"] + zenoh_options.to_argv()
    # A fresh ground station session may not have discovered every agent's config queryable
    # yet although the agent is alive (seen with 25 agents under load: "nothing serves
    # .../config" at once): upload again after a pause; agents accept the same config twice.
    # An upload that failed only after waiting the whole --wait-agents (agents not visible to
    # the ground station at all: a saturated machine) is not retried.
    for attempt in range(1, UPLOAD_ATTEMPTS + 1):
        result.upload_attempts = attempt
        tried = time.monotonic()
        try:
            _ground(children, f"ground_upload{attempt}", ground + ["upload", str(scenario_path)]
                    + common + ["--wait-agents", f"{WAIT_AGENTS_S:g}"], 180)
            break
        except LaunchError:
            if attempt == UPLOAD_ATTEMPTS or time.monotonic() - tried > WAIT_AGENTS_S / 2:
                raise
            time.sleep(3.0)
    _ground(children, "ground_start", ground + ["start", str(scenario_path)] + common
            + ["--ready-timeout", "180", "--start-delay", "1"], 300)
    result.running_s = time.monotonic() - launched
    # t0 = (start sent) + 1 s; the start command returns once every agent acked it.
    end = time.monotonic() + 1.0 + duration_s
    mid = end - duration_s / 2.0
    while time.monotonic() < end:
        if mid is not None and time.monotonic() >= mid:
            mid = None
            on_mid_mission()
        dead = _dead(children)
        if dead:
            raise LaunchError(dead)
        time.sleep(min(0.5, max(0.0, end - time.monotonic())))
    _ground(children, "ground_stop", ground + ["stop", str(scenario_path)] + common, 120)
    time.sleep(0.5)  # the recorder takes the last samples of the stop


def _launcher(
    children: ProcessGroup, scenario_path: Path, fleet: str, duration_s: float, out: Path,
    ports: tuple[int, int], timeout_s: float,
) -> None:
    """`swarm run` as one child (ground station monitor included)."""
    argv = [PY, "-m", "swarm", "run", str(scenario_path), "--out", str(out / "launcher")]
    argv += ["--duration", f"{duration_s:g}", "--fleet", fleet]
    argv += ["--agent-port-base", str(ports[0]), "--plant-port-base", str(ports[1])]
    argv += ["--converge-tol", "1e9"]  # convergence is judged here, from the report
    proc = children.start("launcher", argv)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        from swarm.errors import LaunchError

        raise LaunchError(f"`swarm run` did not finish within {timeout_s:g} s") from None


def _plant_counters(log: Path) -> dict[str, Any]:
    from sitl_plant.testing import tagged_lines

    if not log.exists():
        return {}
    lines = tagged_lines(log.read_text(errors="replace"), "PLANT_STATUS")
    if not lines:
        return {}
    return {**lines[-1].get("counters", {}), **lines[-1].get("autopilot", {})}


def run_fleet(
    scenario_path: Path,
    n_agents: int,
    duration_s: float,
    out: Path,
    *,
    orchestrate: str = "direct",
    warmup_s: float = 3.0,
    startup_timeout_s: float = 300.0,
    fleet: str | None = None,
    topology: str = "peer",
) -> FleetRun:
    """One real run; every process it starts is stopped before it returns."""
    from sitl_plant.testing import free_udp_base
    from swarm.errors import SwarmError
    from swarm.formation.scenario import load_scenario
    from swarm.recording.report import build_report
    from swarm.recording.timing import control_latencies

    scenario = load_scenario(scenario_path)
    fleet = fleet or f"bs{os.getpid()}_{n_agents}_{uuid.uuid4().hex[:6]}"
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    base = free_udp_base(2 * n_agents)
    ports = (base, base + n_agents)
    result = FleetRun(fleet=fleet, out=out, load_at_start=os.getloadavg()[0])
    children = ProcessGroup(logs, cwd=REPO, grace_s=_GRACE_S)
    started = time.monotonic()
    router_port = _free_tcp_port()
    with ProcessSampler(fleet, also=f"tcp/127.0.0.1:{router_port}") as sampler:
        try:
            if orchestrate == "launcher":
                _launcher(children, scenario_path, fleet, duration_s, out, ports,
                          startup_timeout_s + duration_s + 180)
            else:
                def measure_pss() -> None:
                    result.pss_mb = sampler.pss_mb()
                    result.tcp_per_agent = sampler.tcp_per_agent()
                    result.threads_per_agent = sampler.threads_per_agent()

                _direct(
                    children, scenario_path, n_agents, fleet, duration_s, out, ports,
                    startup_timeout_s, result, measure_pss, topology, router_port,
                )
        except SwarmError as exc:
            result.failure = str(exc)
        except Exception as exc:  # e.g. zenoh.ZError: a benchmark records it and goes on
            result.failure = f"{type(exc).__name__}: {exc}"
        finally:
            if orchestrate != "launcher":
                _stop(children, ("agent", "plant"))
                _stop(children, ("recorder",))
                _stop(children, ("router",))
            children.stop_all()
    result.wall_s = time.monotonic() - started
    mcap = out / ("launcher/run.mcap" if orchestrate == "launcher" else "run.mcap")
    if orchestrate == "launcher":
        logs = out / "launcher" / "logs"
    result.plant_counters = _plant_counters(logs / "plant.log")
    agent_logs = [p.read_text(errors="replace") for p in logs.glob("agent*.log")]
    result.agents_holding = sum("holding:" in text for text in agent_logs)
    result.agents_in_error = sum("-> error" in text for text in agent_logs)
    if mcap.exists():
        try:
            result.report = build_report(mcap, scenario=scenario)
            (out / "report.json").write_text(json.dumps(result.report, indent=2))
            result.latency = control_latencies(mcap)
        except SwarmError as exc:
            result.failure = result.failure or f"report: {exc}"
    elif not result.failure:
        result.failure = "no recording"
    t0_ns = result.report.get("t0_ns")
    if t0_ns:
        window_start = t0_ns + int(warmup_s * 1e9)
        result.window = sampler.window(window_start, t0_ns + int(duration_s * 1e9))
    return result
