"""`swarm run` / `swarm demo`: the whole system as separate OS processes on one machine.

Order of start: (router) -> recorder -> plant -> agents -> ground station. The ground station
does the mission (upload, takeoff, start, monitor for the duration, stop); the launcher waits
for it, then stops everything in reverse order (SIGTERM, then SIGKILL after a grace period),
writes report.json and formation.png and prints a summary. Any child dying early, or Ctrl-C,
stops the run the same way. Every child runs in its own session (process group), so a Ctrl-C
at the terminal reaches only the launcher, which tears down in order.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from swarm import keys, transport
from swarm.errors import LaunchError, SwarmError

__all__ = ["main", "main_demo", "RunPlan", "Child", "plan_commands", "DEFAULT_DEMO_DURATION_S"]

DEFAULT_DEMO_DURATION_S = 20.0
_GRACE_S = 5.0


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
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
    secure: bool = False


def _py(module: str) -> list[str]:
    return [sys.executable, "-m", module]


def plan_commands(plan: RunPlan) -> list[Child]:
    """The child processes of a run, in start order (the same CLIs docker-compose uses)."""
    zargs = plan.zenoh.to_argv()
    children: list[Child] = []
    if plan.router_endpoint:
        children.append(
            Child(
                "router",
                _py("swarm.cli") + ["router", "--listen", plan.router_endpoint, "--no-scouting"],
            )
        )
    children.append(
        Child(
            "recorder",
            _py("swarm.cli")
            + ["record", "--fleet", plan.fleet, "--out", str(plan.out / "run.mcap")]
            + ["--scenario", str(plan.scenario)]
            + zargs,
        )
    )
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
            + ["--scenario", str(plan.scenario), "--gcs-port", "0"]
            + ports
            + zargs,
        )
    )
    for agent_id in plan.agents:
        children.append(
            Child(
                f"agent{agent_id}",
                _py("agent_proc") + ["--fleet", plan.fleet, "--id", str(agent_id)] + ports + zargs,
            )
        )
    children.append(
        Child(
            "ground",
            _py("ground_station")
            + ["run", str(plan.scenario), "--fleet", plan.fleet]
            + ["--duration", f"{plan.duration_s:g}"]
            + zargs,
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

    def _start(self, child: Child) -> None:
        log = open(self.logs / f"{child.name}.log", "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child.proc = subprocess.Popen(
            child.argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        log.close()

    def _dead_child(self) -> Child | None:
        for child in self.children:
            if child.proc is not None and child.critical and child.proc.poll() is not None:
                if child.name == "ground" and child.proc.returncode == 0:
                    continue
                return child
        return None

    def _wait_alive(self, session, role: str, ids: set[str] | None, timeout_s: float) -> None:
        """Wait for the liveliness tokens of `ids` (None: any process of the role)."""
        watcher = transport.LivelinessWatcher(session, self.plan.fleet, role)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                up = watcher.alive()
                if (ids is None and up) or (ids is not None and ids <= up):
                    return
                if self.stop_requested.is_set():
                    raise LaunchError(self.reason or "interrupted")
                dead = self._dead_child()
                if dead is not None:
                    raise LaunchError(self._death_message(dead))
                time.sleep(0.05)
            missing = sorted((ids or {"?"}) - watcher.alive())
            raise LaunchError(f"{role} {', '.join(missing)} not alive after {timeout_s:g} s")
        finally:
            watcher.close()

    def _death_message(self, child: Child) -> str:
        tail = (self.logs / f"{child.name}.log").read_text(errors="replace").strip().splitlines()
        last = tail[-1] if tail else ""
        return f"{child.name} exited with code {child.proc.returncode}: {last}"

    def execute(self) -> int:
        by_name = {c.name: c for c in self.children}
        if "router" in by_name:
            self._start(by_name["router"])
            time.sleep(0.5)
        with transport.open_session(self.plan.zenoh) as session:
            self._start(by_name["recorder"])
            self._wait_alive(session, "recorder", None, 30)
            self._start(by_name["plant"])
            self._wait_alive(session, "plant", None, 30)
            for agent_id in self.plan.agents:
                self._start(by_name[f"agent{agent_id}"])
            self._wait_alive(session, "agent", {str(i) for i in self.plan.agents}, 60)
            self._start(by_name["ground"])
            ground = by_name["ground"]
            deadline = time.monotonic() + self.plan.duration_s + 120
            while ground.alive():
                if self.stop_requested.is_set():
                    raise LaunchError(self.reason or "interrupted")
                dead = self._dead_child()
                if dead is not None:
                    raise LaunchError(self._death_message(dead))
                if time.monotonic() > deadline:
                    raise LaunchError("ground station did not finish in time")
                time.sleep(0.1)
            if ground.proc.returncode != 0:
                raise LaunchError(self._death_message(ground))
            # Let the recorder take the last samples of the stop.
            time.sleep(0.5)
        return 0

    def shutdown(self) -> dict[str, int | None]:
        """Stop in reverse start order; SIGKILL what does not stop within the grace period."""
        codes: dict[str, int | None] = {}
        order = [c for c in reversed(self.children) if c.name not in ("recorder", "router")]
        order += [c for c in self.children if c.name == "recorder"]
        order += [c for c in self.children if c.name == "router"]
        for child in order:
            if child.alive():
                _signal_group(child.proc, signal.SIGTERM)
        for child in order:
            if child.proc is None:
                continue
            try:
                child.proc.wait(_GRACE_S)
            except subprocess.TimeoutExpired:
                _signal_group(child.proc, signal.SIGKILL)
                child.proc.wait(5)
            codes[child.name] = child.proc.returncode
        return codes


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


def _summarise(report: dict) -> list[str]:
    form = report.get("formation", {})
    loop = report.get("loop", {})
    ang = form.get("angular_velocity_rad_s", {})
    lines = [
        f"scenario {report.get('scenario')}  agents {report.get('agents')}  "
        f"duration {report.get('duration_s', 0):.1f} s",
        f"steady-state max |e| {form.get('steady_state_max_abs_error_m', float('nan')):.4f} m  "
        f"rms {form.get('rms_error_m', float('nan')):.4f} m  "
        f"settling {form.get('settling_time_s')} s",
    ]
    if ang:
        lines.append(
            f"angular velocity design {_fmt(ang.get('design'))} rad/s, "
            f"measured {_fmt(ang.get('measured'))} rad/s"
        )
    if loop:
        lat = loop.get("latency_ms", {})
        lines.append(
            f"loop rate min {_fmt(loop.get('rate_hz_min'))} Hz, deadline misses "
            f"{_fmt(loop.get('deadline_miss_ratio'))}, latency p50 {_fmt(lat.get('p50'))} ms "
            f"p99 {_fmt(lat.get('p99'))} ms"
        )
    return lines


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)


def _parser(prog: str, demo: bool) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    if not demo:
        parser.add_argument("scenario", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/<name>-<time>)")
    parser.add_argument(
        "--duration", type=float, default=DEFAULT_DEMO_DURATION_S if demo else None,
        help="mission seconds (default: the scenario's duration_s)",
    )
    parser.add_argument("--fleet", default=None, help="fleet name (default: a fresh one)")
    parser.add_argument("--router", action="store_true", help="run through `swarm router` (clients)")
    parser.add_argument("--router-port", type=int, default=7447)
    parser.add_argument("--agent-port-base", type=int, default=14540)
    parser.add_argument("--plant-port-base", type=int, default=14580)
    parser.add_argument(
        "--converge-tol", type=float, default=0.1,
        help="max steady-state |e| (m) for the run to count as converged (exit 1 otherwise)",
    )
    transport.add_zenoh_args(parser)
    return parser


def run(args: argparse.Namespace, scenario_path: Path) -> int:
    from swarm.scenario import load_scenario

    scenario = load_scenario(scenario_path)  # refuse a bad scenario before anything starts
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"{scenario.name}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    fleet = keys.validate_fleet(args.fleet or f"run{os.getpid()}")
    zenoh_opts = transport.ZenohOptions.from_args(args)
    router_endpoint = None
    if args.router:
        router_endpoint = f"tcp/127.0.0.1:{args.router_port}"
        zenoh_opts = transport.ZenohOptions(
            mode="client", connect=(router_endpoint,), scouting=False
        )
    duration = float(args.duration if args.duration is not None else scenario.duration_s)
    plan = RunPlan(
        scenario=scenario_path.resolve(),
        out=out,
        fleet=fleet,
        duration_s=duration,
        agents=list(range(1, scenario_agent_count(scenario) + 1)),
        zenoh=zenoh_opts,
        router_endpoint=router_endpoint,
        agent_port_base=args.agent_port_base,
        plant_port_base=args.plant_port_base,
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
        codes = runner.shutdown()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    (out / "logs" / "exit_codes.json").write_text(json.dumps(codes, indent=2))
    if runner.stop_requested.is_set():
        print(f"swarm run: {runner.reason}; every process stopped", file=sys.stderr)
        return 130
    mcap = out / "run.mcap"
    report: dict = {}
    if mcap.exists():
        try:
            from swarm.plot import plot_run
            from swarm.report import build_report

            report = build_report(mcap, scenario=scenario)
            (out / "report.json").write_text(json.dumps(report, indent=2))
            plot_run(mcap, out / "formation.png")
        except SwarmError as exc:
            failure = failure or f"report: {exc}"
    for line in _summarise(report) if report else []:
        print(line)
    if failure:
        print(f"swarm run: FAILED: {failure} (logs in {out / 'logs'})", file=sys.stderr)
        return 1
    error = report.get("formation", {}).get("steady_state_max_abs_error_m")
    if error is None or not error < args.converge_tol:
        print(
            f"swarm run: FAILED: did not converge (steady-state max |e| {error} m, "
            f"tolerance {args.converge_tol} m)",
            file=sys.stderr,
        )
        return 1
    print(f"swarm run: converged; run directory {out}")
    return 0


def scenario_agent_count(scenario) -> int:
    return len(scenario.formation.positions)


def main(argv: list[str]) -> int:
    args = _parser("swarm run", demo=False).parse_args(argv)
    return run(args, args.scenario)


def main_demo(argv: list[str]) -> int:
    from swarm.scenario import bundled

    args = _parser("swarm demo", demo=True).parse_args(argv)
    return run(args, bundled("paper_square.toml"))
