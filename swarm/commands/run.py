"""`swarm run` / `swarm demo`: the whole system as separate OS processes on one machine.

Order of start: (router) -> recorder -> plant -> agents -> ground station. The ground station
does the mission (upload, takeoff, start, monitor for the duration, stop); the launcher waits
for it, then stops everything in reverse order (SIGTERM, then SIGKILL after a grace period),
writes report.json and formation.png and prints a summary. Any child but an agent dying early,
or Ctrl-C, stops the run the same way. Once the mission is under way an agent that dies does not
stop the run: it is recorded on swarm/<fleet>/events, started again with --respawn, and named in
the summary and the exit code (3: an agent died and did not come back); a scenario's [[faults]]
are applied to the agents' processes (swarm/commands/faults.py). Every child runs in its own
session (process group), so a Ctrl-C at the terminal reaches only the launcher, which tears
down in order.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from swarm import process
from swarm.commands.faults import EXIT_DIED, FaultRunner, check_fault_run, judged_formation
from swarm.commands.progress import Progress
from swarm.commands.summary import summarise as _summarise
from swarm.errors import LaunchError, SwarmError, TransportError
from swarm.mavlink.conventions import DEFAULT_AGENT_PORT_BASE, DEFAULT_PLANT_PORT_BASE
from swarm.net import keys, transport
from swarm.recording.report import convergence_failure

__all__ = ["main", "main_demo", "RunPlan", "Child", "plan_commands", "DEFAULT_DEMO_DURATION_S"]

DEFAULT_DEMO_DURATION_S = 20.0
_GRACE_S = 5.0


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: process.Child | None = None
    critical: bool = True  # its early death aborts the run

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class RunPlan:
    scenario: Path
    out: Path
    fleet: str
    duration_s: float
    agents: list[int]
    zenoh: transport.ZenohOptions
    router_endpoint: str | None
    agent_port_base: int
    plant_port_base: int
    # --secure: per-identity Zenoh client configs (router ACL) and per-vehicle MAVLink keys
    secure_configs: dict[str, Path] | None = None
    mavlink_keys: Path | None = None
    autopilots: tuple[str, ...] = ()  # scenario [agents] autopilot, per agent (empty: PX4)
    view_port: int | None = None  # --view: a `swarm view` child serves Foxglove on this port
    gcs_port: int = 0  # --gcs-port: the plant's ground-station port (QGroundControl), 0: off
    lockstep: bool = False  # --lockstep: the plant owns sim time (sitl_plant.lockstep)
    speed: str = "max"  # --speed X|max with --lockstep
    faults: tuple = ()  # the scenario's [[faults]] (swarm.formation.faults.Fault)
    respawn: bool = False  # --respawn: a dead agent process is started again after 1 s
    rate_hz: float = 50.0


def _py(module: str) -> list[str]:
    return [sys.executable, "-m", module]


def plan_commands(plan: RunPlan) -> list[Child]:
    """The child processes of a run, in start order (the same CLIs docker-compose uses)."""
    shared = plan.zenoh.to_argv()

    def zargs(identity: str) -> list[str]:
        if plan.secure_configs is None:
            return shared
        conf = str(plan.secure_configs[identity])
        return ["--zenoh-mode", "client", "--zenoh-config", conf, "--no-scouting"]

    def key_args(vehicle: int | None) -> list[str]:
        if plan.mavlink_keys is None:
            return []
        from swarm.mavlink import signing

        path = plan.mavlink_keys if vehicle is None else signing.key_path(plan.mavlink_keys, vehicle)
        return ["--mavlink-key", str(path)]

    children: list[Child] = []
    if plan.router_endpoint:
        router = _py("swarm") + ["router", "--listen", plan.router_endpoint]
        if plan.secure_configs is not None:
            router += ["--zenoh-config", str(plan.secure_configs["router"]), "--no-scouting"]
        children.append(Child("router", router))
    children.append(
        Child(
            "recorder",
            _py("swarm")
            + ["record", "--fleet", plan.fleet, "--out", str(plan.out / "run.mcap")]
            + ["--scenario", str(plan.scenario)]
            + (["--lockstep"] if plan.lockstep else [])
            + zargs("recorder"),
        )
    )
    if plan.view_port is not None:  # it reads what the recorder reads
        view = ["view", "--fleet", plan.fleet, "--port", str(plan.view_port)]
        children.append(Child("viewer", _py("swarm") + view + zargs("recorder")))
    ports = [
        "--agent-port-base",
        str(plan.agent_port_base),
        "--plant-port-base",
        str(plan.plant_port_base),
    ]
    children.append(
        Child(
            "plant",
            _py("sitl_plant")
            + ["--vehicles", str(len(plan.agents)), "--fleet", plan.fleet]
            + ["--scenario", str(plan.scenario)]
            + (["--autopilot", ",".join(plan.autopilots)] if plan.autopilots else [])
            + ["--gcs-port", str(plan.gcs_port)]
            + (["--lockstep", "--speed", plan.speed] if plan.lockstep else [])
            + (["--lockstep-gated"] if plan.lockstep and plan.faults else [])
            + ports
            + key_args(None)
            + zargs("plant"),
        )
    )
    for agent_id in plan.agents:
        children.append(
            Child(
                f"agent{agent_id}",
                _py("agent_proc")
                + ["--fleet", plan.fleet, "--id", str(agent_id)]
                + (["--autopilot", plan.autopilots[agent_id - 1]] if plan.autopilots else [])
                + (["--lockstep"] if plan.lockstep else [])
                + ports
                + key_args(agent_id)
                + zargs(f"agent{agent_id}"),
            )
        )
    children.append(
        Child(
            "ground",
            _py("ground_station")
            + ["run", str(plan.scenario), "--fleet", plan.fleet]
            + ["--duration", f"{plan.duration_s:g}"]
            + (["--lockstep"] if plan.lockstep else [])
            + zargs("ground"),
        )
    )
    return children


class _Run:
    def __init__(self, plan: RunPlan) -> None:
        self.plan = plan
        self.children = plan_commands(plan)
        self.logs = plan.out / "logs"
        self.stop_requested = threading.Event()
        self.reason = ""
        self.faults = None  # FaultRunner, once the agents are up
        self.retired: list[process.Child] = []  # agent processes that died and were replaced
        self._incarnations: dict[int, int] = {}

    def _respawn(self, agent_id: int) -> process.Child:
        """A new process of agent agent_id (its log: logs/agent<i>.<k>.log)."""
        child = next(c for c in self.children if c.name == f"agent{agent_id}")
        if child.proc is not None:
            self.retired.append(child.proc)
        k = self._incarnations[agent_id] = self._incarnations.get(agent_id, 0) + 1
        name = f"agent{agent_id}.{k}"
        child.proc = process.start(child.argv, name=name, log=self.logs / f"{name}.log")
        return child.proc

    def _agent_proc(self, agent_id: int) -> process.Child | None:
        return next(c.proc for c in self.children if c.name == f"agent{agent_id}")

    def _start(self, child: Child) -> None:
        child.proc = process.start(child.argv, name=child.name, log=self.logs / f"{child.name}.log")

    def _dead_child(self) -> Child | None:
        for child in self.children:
            if child.proc is not None and child.critical and child.proc.poll() is not None:
                if child.name == "ground" and child.proc.returncode == 0:
                    continue
                return child
        return None

    def _wait_alive(self, session, role: str, ids: set[str] | None, timeout_s: float) -> None:
        """Wait for the liveliness tokens of `ids` (None: any process of the role)."""

        def check() -> None:
            if self.stop_requested.is_set():
                raise LaunchError(self.reason or "interrupted")
            dead = self._dead_child()
            if dead is not None:
                raise LaunchError(self._death_message(dead))

        try:
            transport.wait_alive(session, self.plan.fleet, role, ids, timeout_s, check)
        except TransportError as exc:
            raise LaunchError(str(exc)) from exc

    def _wait_serving(self, viewer: Child, timeout_s: float) -> str:
        """Wait for `swarm view` to say it serves: its log line, not a liveliness token (it
        runs as the recorder's identity, whose --secure ACL allows the recorder's token only)."""
        log = self.logs / f"{viewer.name}.log"
        deadline = time.monotonic() + timeout_s
        while (served := re.search(r" on (ws://\S+)", log.read_text(errors="replace"))) is None:
            dead = self._dead_child()
            if dead is not None:
                raise LaunchError(self._death_message(dead))
            if time.monotonic() > deadline:
                raise LaunchError(f"viewer not serving on port {self.plan.view_port} after {timeout_s:g} s")
            time.sleep(0.05)
        return served.group(1)

    def _death_message(self, child: Child) -> str:
        tail = (self.logs / f"{child.name}.log").read_text(errors="replace").strip().splitlines()
        last = tail[-1] if tail else ""
        return f"{child.name} exited with code {child.proc.returncode}: {last}"

    def execute(self) -> int:
        by_name = {c.name: c for c in self.children}
        if "router" in by_name:
            self._start(by_name["router"])
        with self._open_session() as session:
            try:
                return self._execute(session, by_name)
            finally:
                self.close_faults()

    def _execute(self, session, by_name: dict[str, Child]) -> int:
        self._start(by_name["recorder"])
        self._wait_alive(session, "recorder", None, 30)
        if "viewer" in by_name:
            self._start(by_name["viewer"])
            url = self._wait_serving(by_name["viewer"], 30)
            print(f"swarm run: live view: {url}", flush=True)
        self._start(by_name["plant"])
        self._wait_alive(session, "plant", None, 30)
        for agent_id in self.plan.agents:
            self._start(by_name[f"agent{agent_id}"])
        # Many agent processes start slowly on a small machine (imports on 2 cores).
        self._wait_alive(session, "agent", {str(i) for i in self.plan.agents}, max(60, 2 * len(self.plan.agents)))
        self.faults = FaultRunner(
            session, self.plan.fleet, self.plan.faults, agents=self.plan.agents,
            agent_child=self._agent_proc, respawn=self._respawn, lockstep=self.plan.lockstep,
            period_ns=round(1e9 / self.plan.rate_hz), respawn_dead=self.plan.respawn,
            log=lambda text: print(text, file=sys.stderr, flush=True),
        )
        for agent_id in self.plan.agents:
            child = by_name[f"agent{agent_id}"]
            child.critical = False  # from here on an agent's death is an event, not the end
            self.faults.watch(agent_id, child.proc)
        self._start(by_name["ground"])
        ground = by_name["ground"]
        if self.plan.lockstep:
            # Sim time may run slower than wall time (a loaded machine, many agents); the
            # plant drops a hung agent, so this is only a net under the net.
            deadline = time.monotonic() + (self.plan.duration_s + 60) * 20
        else:
            deadline = time.monotonic() + self.plan.duration_s + 120
        with Progress(session, self.plan.fleet, self.plan.duration_s) as progress:
            while ground.alive():
                if self.stop_requested.is_set():
                    raise LaunchError(self.reason or "interrupted")
                dead = self._dead_child()
                if dead is not None:
                    raise LaunchError(self._death_message(dead))
                if time.monotonic() > deadline:
                    raise LaunchError("ground station did not finish in time")
                self.faults.poll()
                progress.tick()
                time.sleep(0.1)
        self.faults.poll()
        if ground.proc.returncode != 0:
            raise LaunchError(self._death_message(ground))
        # Let the recorder take the last samples of the stop.
        time.sleep(0.5)
        self.faults.poll()
        return 0

    def close_faults(self) -> None:
        if self.faults is not None:
            self.faults.close()

    def _open_session(self):
        """The launcher's own (read-only) session; a client retries until the router is up."""
        opts = self.plan.zenoh
        if self.plan.secure_configs is not None:
            conf = str(self.plan.secure_configs["launcher"])
            opts = transport.ZenohOptions(mode="client", config_file=conf, scouting=False)
        deadline = time.monotonic() + 20
        while True:
            try:
                return transport.open_session(opts)
            except SwarmError:
                if opts.mode != "client" or time.monotonic() > deadline:
                    raise
                dead = self._dead_child()
                if dead is not None:
                    raise LaunchError(self._death_message(dead)) from None
                time.sleep(0.2)

    def shutdown(self) -> dict[str, int | None]:
        """Stop in reverse start order, the recorder last; SIGKILL what does not stop within the
        grace period. The router is stopped once the others are gone, with a grace of its own:
        stopped with them, it closed its clients' transports while they were closing theirs,
        and on a loaded machine that outlasted the shared 5 s (the S13 rehearsal, 2026-12-22:
        the TLS router of test_launcher's secure run was SIGKILLed, exit -9)."""
        order = [c for c in reversed(self.children) if c.name not in ("recorder", "router")]
        order += [c for c in self.children if c.name == "recorder"]
        routers = [c for c in self.children if c.name == "router"]
        codes = process.stop_all([c.proc for c in order if c.proc is not None], _GRACE_S)
        codes.update(process.stop_all([c.proc for c in routers if c.proc is not None], _GRACE_S))
        codes.update({p.name: p.returncode for p in self.retired})
        return codes


def _parser(prog: str, demo: bool) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    if not demo:
        parser.add_argument("scenario", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/<name>-<time>)")
    parser.add_argument(
        "--duration", type=float, default=DEFAULT_DEMO_DURATION_S if demo else None,
        help="mission seconds (default: the scenario's duration_s)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an earlier run in --out (refused otherwise)"
    )
    parser.add_argument("--fleet", default=None, help="fleet name (default: a fresh one)")
    parser.add_argument(
        "--view", nargs="?", type=int, const=8765, metavar="PORT",
        help="also serve the fleet live to Foxglove (swarm view) on PORT (default 8765)",
    )
    parser.add_argument(
        "--gcs-port", type=int, default=0,
        help="UDP port the plant also sends every vehicle to, for QGroundControl (14550); 0: off",
    )
    parser.add_argument(
        "--lockstep", action="store_true",
        help="lockstep simulated time: the plant steps only when every agent sent its tick (deterministic)",
    )
    parser.add_argument(
        "--speed", default="max", metavar="X|max",
        help="with --lockstep: pace sim time to X times wall time when it can; max (default): no pacing",
    )
    parser.add_argument(
        "--router", action="store_true",
        help=f"every process a client of one `swarm router` (the default from {ROUTER_FROM_AGENTS} agents)",
    )
    parser.add_argument(
        "--peer", action="store_true",
        help="peer mode with multicast scouting on lo (a full mesh: every process connects to"
        f" every other; the default below {ROUTER_FROM_AGENTS} agents)",
    )
    parser.add_argument("--router-port", type=int, default=0, help="the router's TCP port (default: a free one)")
    parser.add_argument(
        "--secure", action="store_true",
        help="through a router with user/password login and a per-identity ACL, and MAVLink "
        "signing with one key per vehicle (implies --router)",
    )
    parser.add_argument("--tls", action="store_true", help="with --secure: TLS to the router")
    parser.add_argument("--agent-port-base", type=int, default=DEFAULT_AGENT_PORT_BASE)
    parser.add_argument(
        "--plant-port-base", type=int, default=None,
        help=f"default {DEFAULT_PLANT_PORT_BASE}, or right after the agents' ports when a large fleet's would overlap",
    )
    parser.add_argument(
        "--converge-tol", type=float, default=0.1,
        help="max steady-state |e| (m) outside the machine's stalls for the run to count as converged (exit 1 otherwise)",
    )
    parser.add_argument(
        "--respawn", action="store_true",
        help="start an agent process that died again after 1 s (as ROS 2 launch's respawn);"
        " one that is back in the mission counts as recovered",
    )
    transport.add_zenoh_args(parser)
    return parser


RUN_FILES = ("run*.mcap", "report.json", "formation.png", "logs/*.log", "logs/exit_codes.json")


# Fleets of this many agents or more run through a router by default (see run()).
ROUTER_FROM_AGENTS = 10


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _prepare_out(out: Path, overwrite: bool) -> None:
    """The run directory, empty of an earlier run's files (refused unless overwrite)."""
    old = sorted(p for pattern in RUN_FILES for p in out.glob(pattern))
    if old and not overwrite:
        raise SwarmError(
            f"--out {out} holds an earlier run ({', '.join(p.name for p in old[:3])}"
            f"{', ...' if len(old) > 3 else ''}): choose another directory or pass --overwrite"
        )
    for p in old:
        p.unlink()
    (out / "logs").mkdir(parents=True, exist_ok=True)


def run(args: argparse.Namespace, scenario_path: Path) -> int:
    from swarm.formation.scenario import load_scenario

    scenario = load_scenario(scenario_path)  # refuse a bad scenario before anything starts
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"{scenario.name}-{stamp}"
    _prepare_out(out, args.overwrite)
    fleet = keys.validate_fleet(args.fleet or f"run{os.getpid()}")
    zenoh_opts = transport.ZenohOptions.from_args(args)
    router_endpoint = None
    n_agents = scenario_agent_count(scenario)
    # The topology (issue 14, measured here): from ROUTER_FROM_AGENTS agents every process is a
    # client of one router (25 agents: 23% less of the machine than the peer mesh, one connection
    # per agent; henneberg_20 converges through it, not as peers); smaller fleets stay peers (the
    # paper square: latency p50 7.6 ms against 18.4 ms, max |e| 0.008 m against 0.020 m).
    # --router / --peer choose; Zenoh flags of one's own (--connect, --zenoh-mode,
    # --zenoh-config) are used as given, without a router of the run's own.
    own_zenoh = bool(args.connect or args.zenoh_config or args.zenoh_mode != "peer")
    by_size = n_agents >= ROUTER_FROM_AGENTS and not (args.peer or own_zenoh)
    if args.router or args.secure or args.tls or by_size:
        scheme = "tls" if args.tls else "tcp"
        router_endpoint = f"{scheme}/127.0.0.1:{args.router_port or _free_tcp_port()}"
        zenoh_opts = transport.ZenohOptions(
            mode="client", connect=(router_endpoint,), scouting=False
        )
    plant_port_base = args.plant_port_base
    if plant_port_base is None:
        plant_port_base = DEFAULT_PLANT_PORT_BASE
        if args.agent_port_base < plant_port_base + n_agents and plant_port_base < args.agent_port_base + n_agents:
            plant_port_base = args.agent_port_base + n_agents
    secure_configs = mavlink_keys = None
    secrets = None
    if args.secure or args.tls:
        import tempfile

        from swarm.mavlink import signing
        from swarm.net import security

        # Secrets stay out of the run directory (it is meant to be shared).
        secrets = tempfile.TemporaryDirectory(prefix="swarm-secure-")
        secure_configs = security.write_secure_configs(
            Path(secrets.name) / "zenoh", fleet, n_agents, router_endpoint, tls=args.tls
        )
        mavlink_keys = Path(secrets.name) / "mavlink"
        signing.make_keys(mavlink_keys, n_agents)
    duration = float(args.duration if args.duration is not None else scenario.duration_s)
    check_fault_run(args, scenario, duration)
    plan = RunPlan(
        scenario=scenario_path.resolve(),
        out=out,
        fleet=fleet,
        duration_s=duration,
        agents=list(range(1, n_agents + 1)),
        zenoh=zenoh_opts,
        router_endpoint=router_endpoint,
        agent_port_base=args.agent_port_base,
        plant_port_base=plant_port_base,
        secure_configs=secure_configs,
        mavlink_keys=mavlink_keys,
        autopilots=tuple(scenario.autopilots),
        view_port=args.view,
        gcs_port=args.gcs_port,
        lockstep=args.lockstep,
        speed=_speed(args, float(scenario.rate_hz)),
        faults=tuple(scenario.faults),
        respawn=bool(getattr(args, "respawn", False)),
        rate_hz=float(scenario.rate_hz),
    )
    runner = _Run(plan)

    def on_signal(signum, _frame):
        runner.reason = f"interrupted by {signal.Signals(signum).name}"
        runner.stop_requested.set()

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    print(f"swarm run: {scenario.name}, {len(plan.agents)} agents, fleet {fleet}, {duration:g} s -> {out}")
    failure = ""
    try:
        runner.execute()
    except SwarmError as exc:
        failure = str(exc)
    finally:
        runner.close_faults()
        codes = runner.shutdown()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        if secrets is not None:
            secrets.cleanup()
    (out / "logs" / "exit_codes.json").write_text(json.dumps(codes, indent=2))
    if runner.stop_requested.is_set():
        print(f"swarm run: {runner.reason}; every process stopped", file=sys.stderr)
        return 130
    mcap = out / "run.mcap"
    report: dict = {}
    if mcap.exists():
        try:
            from swarm.recording.plot import plot_run
            from swarm.recording.report import build_report

            report = build_report(mcap, scenario=scenario)
            (out / "report.json").write_text(json.dumps(report, indent=2))
            plot_run(mcap, out / "formation.png")
        except SwarmError as exc:
            failure = failure or f"report: {exc}"
    for line in _summarise(report) if report else []:
        print(line)
    deaths = runner.faults.deaths if runner.faults is not None else []
    for death in deaths:
        print(f"died: {death.text()}")
    if failure:
        print(f"swarm run: FAILED: {failure} (logs in {out / 'logs'})", file=sys.stderr)
        return 1
    lost = [d for d in deaths if not d.recovered]
    if lost:
        names = ", ".join(sorted({d.process for d in lost}))
        print(f"swarm run: FAILED: process(es) died and did not come back: {names}", file=sys.stderr)
        return EXIT_DIED
    why = convergence_failure(judged_formation(report), args.converge_tol)
    if why:
        print(f"swarm run: FAILED: did not converge ({why})", file=sys.stderr)
        return 1
    print(f"swarm run: converged; run directory {out}")
    return 0


def _speed(args: argparse.Namespace, rate_hz: float) -> str:
    """--speed, checked here so a bad value fails before any child starts."""
    if not args.lockstep:
        if args.speed != "max":
            raise SwarmError(f"--speed {args.speed}: only with --lockstep (real time runs at wall speed)")
        return args.speed
    period_ms = 1000.0 / rate_hz
    if abs(period_ms - round(period_ms)) > 1e-9:
        raise SwarmError(
            f"--lockstep: agents.rate_hz = {rate_hz:g} has a period of {period_ms:g} ms; lockstep"
            " needs a whole number of ms (time_boot_ms carries the tick)"
        )
    if args.speed != "max":
        try:
            ok = float(args.speed) > 0
        except ValueError:
            ok = False
        if not ok:
            raise SwarmError(f"--speed {args.speed!r}: expected a number > 0 or max")
    return args.speed


def scenario_agent_count(scenario) -> int:
    return scenario.n_agents


def main(argv: list[str]) -> int:
    args = _parser("swarm run", demo=False).parse_args(argv)
    return run(args, args.scenario)


def main_demo(argv: list[str]) -> int:
    from swarm.formation.scenario import bundled

    args = _parser("swarm demo", demo=True).parse_args(argv)
    return run(args, bundled("paper_square.toml"))
