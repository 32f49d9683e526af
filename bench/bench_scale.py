"""Scale: real multi-process runs over fleet sizes and control rates (not a test).

Each configuration is one real run on this machine: the recorder, the SITL plant and one agent
process per vehicle, started with the exact command lines `swarm run` uses
(swarm.commands.run.plan_commands), but without the ground station's live monitor: the mission is
driven by one-shot ground station commands (`upload`, `start`, then `stop` after the
duration), so nothing but the fleet itself runs during the measurement. `--orchestrate
launcher` runs `swarm run` instead (monitor included) for comparison.

Scenarios: 4 agents fly the paper's square (scenarios/paper_square.toml); larger fleets fly a
generated minimally rigid formation (swarm.formation.scenario.henneberg_scenario_toml: Henneberg type-I,
jittered 10 m grid, so d* is mostly 10-15 m) that spins about its centroid at --omega rad/s,
from a small --perturbation. The scenario file is written with the wanted [agents] rate_hz.

Measured per run:
- from the recording (swarm.recording.report.build_report): per-agent control rate (min, median),
  deadline-miss ratio, data age, neighbour age, recorder gaps by sequence number, steady-state
  max |e| from the plant's truth (last half of the mission);
- neighbour-state-to-setpoint latency: for every control report and every neighbour it used,
  control instant + compute time - the neighbour state's stamp (p50, p99);
- CPU (percent of one core) and memory per process and in total: every second psutil finds the
  processes with `--fleet <fleet>` in their command line; CPU is the change of user + system
  time over the mission window (t0 + --warmup .. t0 + duration); also the whole machine's busy
  CPU and what other processes used, and the load average (os.getloadavg), since other work
  may share the machine.

A configuration "holds the rate" when every agent's achieved rate is >= 99 % of nominal and
fewer than 1 % of its control ticks missed their deadline; it "converges" when the steady-state
max |e| is below --converge-tol.

    swarm bench scale [--agents 4,10,25,50,100] [--rate 50,20] [--duration 30] [--repeat 1] [--json]
Writes bench/results/scale.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import RESULTS, emit, machine  # noqa: E402

__all__ = [
    "main",
    "REQUIRED_KEYS",
    "scenario_text",
    "ProcessSampler",
    "FleetRun",
    "run_fleet",
    "bench_config",
    "write_rows",
    "markdown_table",
    "median_row",
    "stop_on_sigterm",
]

PY = sys.executable
# Keys every scale row carries (the contract; tests/test_bench_smoke.py checks them).
REQUIRED_KEYS = (
    "agents",
    "rate_hz",
    "rate_hz_min",
    "deadline_miss_ratio",
    "latency_ms",
    "data_age_ms",
    "cpu_percent_total",
    "rss_mb_total",
    "recorder_gaps",
    "steady_state_max_abs_error_m",
)
_GRACE_S = 10.0
UPLOAD_ATTEMPTS = 3
WAIT_AGENTS_S = 60.0


# --- scenarios ------------------------------------------------------------------------------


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


# --- sampling the run's processes -----------------------------------------------------------


def _role(cmdline: list[str]) -> str:
    joined = " ".join(cmdline)
    if "agent_proc" in joined:
        try:
            return f"agent{cmdline[cmdline.index('--id') + 1]}"
        except (ValueError, IndexError):
            return "agent?"
    if "sitl_plant" in joined:
        return "plant"
    if "ground_station" in joined:
        return "ground"
    if " record " in f" {joined} ":
        return "recorder"
    if " router " in f" {joined} ":
        return "router"
    if " run " in f" {joined} ":
        return "launcher"
    return "other"


def _in_fleet(cmdline: list[str], fleet: str) -> bool:
    for k, arg in enumerate(cmdline):
        if arg == "--fleet" and k + 1 < len(cmdline) and cmdline[k + 1] == fleet:
            return True
        if arg == f"--fleet={fleet}":
            return True
    return False


def _busy_s(t: Any) -> float:
    """Machine CPU seconds not idle (all cores)."""
    return sum(t) - t.idle - getattr(t, "iowait", 0.0)


@dataclass
class _Sample:
    wall_ns: int
    load_1m: float
    machine_busy_s: float
    procs: dict[int, tuple[str, float, int]]  # pid -> (role, cpu_s, rss_bytes)


class ProcessSampler:
    """Every interval_s: the processes with `--fleet <fleet>` in their command line (psutil),
    their CPU time and RSS, the 1-minute load average and the machine's busy CPU time."""

    def __init__(self, fleet: str, interval_s: float = 1.0) -> None:
        self.fleet = fleet
        self.interval_s = interval_s
        self.samples: list[_Sample] = []
        self._known: dict[int, tuple[psutil.Process, str]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sampler", daemon=True)

    def __enter__(self) -> ProcessSampler:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(10)

    def _scan(self) -> None:
        for proc in psutil.process_iter(["pid", "cmdline"]):
            pid = proc.info["pid"]
            if pid in self._known:
                continue
            cmdline = proc.info["cmdline"] or []
            if _in_fleet(cmdline, self.fleet):
                self._known[pid] = (proc, _role(cmdline))

    def sample_once(self) -> None:
        self._scan()
        procs: dict[int, tuple[str, float, int]] = {}
        for pid, (proc, role) in list(self._known.items()):
            try:
                with proc.oneshot():
                    t = proc.cpu_times()
                    rss = proc.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                del self._known[pid]
                continue
            procs[pid] = (role, t.user + t.system, rss)
        self.samples.append(
            _Sample(time.time_ns(), os.getloadavg()[0], _busy_s(psutil.cpu_times()), procs)
        )

    def _loop(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.sample_once()
            except Exception as exc:  # a sampler failure must not kill the run; it is reported
                self.samples.append(_Sample(time.time_ns(), math.nan, math.nan, {}))
                print(f"bench scale: sampler: {exc}", file=sys.stderr)
            self._stop.wait(max(0.0, self.interval_s - (time.monotonic() - started)))

    def pss_mb(self) -> dict[str, float]:
        """Proportional set size per role group right now (shared pages split between
        processes, so it sums to what the fleet really occupies). Reads smaps: call once."""
        out: dict[str, float] = {}
        for proc, role in list(self._known.values()):
            try:
                pss = proc.memory_full_info().pss / 2**20
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, AttributeError):
                continue
            group = "agents" if role.startswith("agent") else role
            out[group] = out.get(group, 0.0) + pss
        return out

    def tcp_per_agent(self) -> dict[str, float] | None:
        """TCP connections of each agent right now (the Zenoh peer mesh: every peer on the
        machine, not only this fleet), {median, max}."""
        counts = []
        for proc, role in list(self._known.values()):
            if not role.startswith("agent"):
                continue
            try:
                counts.append(len(proc.net_connections(kind="tcp")))
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
        if not counts:
            return None
        return {"median": float(np.median(counts)), "max": float(max(counts))}

    def window(self, start_ns: int, end_ns: int) -> dict[str, Any]:
        """CPU % (of one core) and RSS per process over [start_ns, end_ns], grouped by role."""
        inside = [s for s in self.samples if start_ns <= s.wall_ns <= end_ns]
        if len(inside) < 2:
            return {"samples": len(inside)}
        first: dict[int, tuple[int, float]] = {}
        last: dict[int, tuple[int, float]] = {}
        roles: dict[int, str] = {}
        rss: dict[int, list[int]] = {}
        for s in inside:
            for pid, (role, cpu_s, rss_b) in s.procs.items():
                first.setdefault(pid, (s.wall_ns, cpu_s))
                last[pid] = (s.wall_ns, cpu_s)
                roles[pid] = role
                rss.setdefault(pid, []).append(rss_b)
        cpu: dict[int, float] = {}
        for pid, (t1, c1) in last.items():
            t0, c0 = first[pid]
            if t1 > t0:
                cpu[pid] = 100.0 * (c1 - c0) / ((t1 - t0) / 1e9)
        mem = {pid: float(np.median(v)) / 2**20 for pid, v in rss.items()}
        span_s = (inside[-1].wall_ns - inside[0].wall_ns) / 1e9
        machine_pct = 100.0 * (inside[-1].machine_busy_s - inside[0].machine_busy_s) / span_s
        total_cpu = float(sum(cpu.values()))
        loads = [s.load_1m for s in inside if math.isfinite(s.load_1m)]
        return {
            "samples": len(inside),
            "cpu_percent": _grouped(cpu, roles),
            "rss_mb": _grouped(mem, roles),
            "cpu_percent_total": total_cpu,
            "rss_mb_total": float(sum(mem.values())),
            "machine_cpu_percent": machine_pct,
            "other_cpu_percent": machine_pct - total_cpu,
            "busiest_process": _busiest(cpu, roles),
            "load_avg_1m": {
                "median": float(np.median(loads)) if loads else None,
                "max": float(max(loads)) if loads else None,
            },
        }


def _grouped(values: dict[int, float], roles: dict[int, str]) -> dict[str, Any]:
    """Per role: the single value (plant, recorder, ...) or agent {min, median, max, total}."""
    out: dict[str, Any] = {}
    agents = [v for pid, v in values.items() if roles[pid].startswith("agent")]
    if agents:
        out["agent"] = {
            "min": float(min(agents)),
            "median": float(np.median(agents)),
            "max": float(max(agents)),
            "total": float(sum(agents)),
        }
    for pid, v in values.items():
        role = roles[pid]
        if not role.startswith("agent"):
            out[role] = out.get(role, 0.0) + float(v)
    return out


def _busiest(cpu: dict[int, float], roles: dict[int, str]) -> dict[str, Any] | None:
    if not cpu:
        return None
    pid = max(cpu, key=cpu.get)
    return {"role": roles[pid], "cpu_percent": cpu[pid]}


# --- one run --------------------------------------------------------------------------------


class _Nb(msgspec.Struct):
    stamp_ns: int


class _Timing(msgspec.Struct):
    compute_s: float = 0.0


class _Control(msgspec.Struct):
    stamp_ns: int
    t_s: float | None = None
    neighbours: list[_Nb] = []
    holding: bool = False
    timing: _Timing = msgspec.field(default_factory=_Timing)


_control_dec = msgspec.json.Decoder(_Control)


def control_latencies(mcap: Path) -> dict[str, Any]:
    """Neighbour-state-to-setpoint latency over the mission: for every control report and every
    neighbour state it used, (control instant + compute time) - the state's stamp."""
    from swarm.recording.mcap_io import iter_records

    lat_ms: list[float] = []
    holding = reports = 0
    for rec in iter_records(mcap, lambda t: t.endswith("/control")):
        try:
            c = _control_dec.decode(rec.data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            continue
        if c.t_s is None or c.t_s < 0:
            continue
        reports += 1
        holding += c.holding
        sent_ns = c.stamp_ns + c.timing.compute_s * 1e9
        lat_ms.extend((sent_ns - nb.stamp_ns) / 1e6 for nb in c.neighbours)
    arr = np.asarray(lat_ms, dtype=float)
    return {
        "p50": float(np.percentile(arr, 50)) if arr.size else None,
        "p99": float(np.percentile(arr, 99)) if arr.size else None,
        "reports": reports,
        "holding_reports": holding,
    }


@dataclass
class FleetRun:
    """What one run produced: the report, the process windows, timings, and a failure text."""

    fleet: str
    out: Path
    report: dict[str, Any] = field(default_factory=dict)
    window: dict[str, Any] = field(default_factory=dict)
    pss_mb: dict[str, float] = field(default_factory=dict)
    tcp_per_agent: dict[str, float] | None = None
    latency: dict[str, Any] = field(default_factory=dict)
    startup_s: float | None = None
    upload_attempts: int = 0
    wall_s: float = 0.0
    load_at_start: float = 0.0
    plant_counters: dict[str, Any] = field(default_factory=dict)
    agents_holding: int = 0
    agents_in_error: int = 0
    failure: str = ""


class _Children:
    """Child processes in their own process groups (logs in out/logs); all stopped on close."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        with open(self.logs / f"{name}.log", "wb") as log:
            proc = subprocess.Popen(
                argv,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
                cwd=REPO,
                start_new_session=True,
            )
        self.procs[name] = proc
        return proc

    def dead(self) -> str | None:
        for name, proc in self.procs.items():
            if proc.poll() is not None and not name.startswith("ground"):
                tail = (self.logs / f"{name}.log").read_text(errors="replace").strip().splitlines()
                return f"{name} exited with code {proc.returncode}: {tail[-1] if tail else ''}"
        return None

    def stop(self, names: list[str]) -> None:
        """SIGTERM to each group, then SIGKILL what is still there after the grace period."""
        procs = [self.procs[n] for n in names if n in self.procs]
        for proc in procs:
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + _GRACE_S
        for proc in procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(10)

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                _signal_group(proc, signal.SIGKILL)
                proc.wait(10)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """Only for a child not yet reaped (poll() is None just before): its pid, hence its group
    id, cannot have been reused. pids wrap quickly here (pid_max 32768, and every thread of
    100 agent processes takes one), so a signal to a reaped child's group could hit a stranger."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _wait_alive(children: _Children, fleet: str, role: str, ids: set[str] | None, timeout_s: float) -> None:
    from swarm.errors import LaunchError
    from swarm.net import transport

    # Not `with`: under a saturated CPU the close can time out (zenoh.ZError) after the wait
    # succeeded; that must not fail the run.
    session = transport.open_session(transport.ZenohOptions())
    try:
        watcher = transport.LivelinessWatcher(session, fleet, role)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                up = watcher.alive()
                if (ids is None and up) or (ids is not None and ids <= up):
                    return
                dead = children.dead()
                if dead:
                    raise LaunchError(dead)
                time.sleep(0.1)
            up = watcher.alive()
            missing = sorted((ids or {"?"}) - up, key=lambda x: (len(x), x))
            raise LaunchError(
                f"{role}: {len(missing)} not alive after {timeout_s:g} s"
                f" ({len(up)} up; missing {', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''})"
            )
        finally:
            watcher.close()
    finally:
        try:
            session.close()
        except Exception as exc:  # zenoh.ZError "close operation timed out" under load
            print(f"bench scale: closing the liveliness session: {exc}", file=sys.stderr)


def _ground(children: _Children, name: str, argv: list[str], timeout_s: float) -> None:
    from swarm.errors import LaunchError

    proc = children.start(name, argv)
    try:
        code = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        _signal_group(proc, signal.SIGKILL)
        proc.wait(10)
        raise LaunchError(f"ground station `{name}` did not finish within {timeout_s:g} s") from None
    if code != 0:
        lines = (children.logs / f"{name}.log").read_text(errors="replace").strip().splitlines()
        said = [line for line in lines if line.startswith("swarm-ground:")]
        last = (said or lines or [""])[-1]
        raise LaunchError(f"ground station `{name}` exited {code}: {last[:300]}")


def _direct(
    children: _Children,
    scenario_path: Path,
    n_agents: int,
    fleet: str,
    duration_s: float,
    out: Path,
    ports: tuple[int, int],
    startup_timeout_s: float,
    result: FleetRun,
    on_mid_mission: Callable[[], None] = lambda: None,
) -> None:
    """Recorder, plant, agents as `swarm run` starts them; the mission by one-shot ground
    commands (no monitor). Sets result.startup_s (first child to every agent alive) and
    result.upload_attempts."""
    from swarm.commands.run import RunPlan, plan_commands
    from swarm.errors import LaunchError
    from swarm.net import transport

    plan = RunPlan(
        scenario=scenario_path,
        out=out,
        fleet=fleet,
        duration_s=duration_s,
        agents=list(range(1, n_agents + 1)),
        zenoh=transport.ZenohOptions(),
        router_endpoint=None,
        agent_port_base=ports[0],
        plant_port_base=ports[1],
    )
    by_name = {c.name: c for c in plan_commands(plan)}
    started = time.monotonic()
    children.start("recorder", by_name["recorder"].argv)
    _wait_alive(children, fleet, "recorder", None, 60)
    children.start("plant", by_name["plant"].argv)
    _wait_alive(children, fleet, "plant", None, 60)
    for i in plan.agents:
        children.start(f"agent{i}", by_name[f"agent{i}"].argv)
    _wait_alive(children, fleet, "agent", {str(i) for i in plan.agents}, startup_timeout_s)
    result.startup_s = time.monotonic() - started
    ground = [PY, "-m", "ground_station"]
    common = ["--fleet", fleet, "--timeout", "5", "--retries", "3"]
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
    # t0 = (start sent) + 1 s; the start command returns once every agent acked it.
    end = time.monotonic() + 1.0 + duration_s
    mid = end - duration_s / 2.0
    while time.monotonic() < end:
        if mid is not None and time.monotonic() >= mid:
            mid = None
            on_mid_mission()
        dead = children.dead()
        if dead:
            raise LaunchError(dead)
        time.sleep(min(0.5, max(0.0, end - time.monotonic())))
    _ground(children, "ground_stop", ground + ["stop", str(scenario_path)] + common, 120)
    time.sleep(0.5)  # the recorder takes the last samples of the stop


def _launcher(
    children: _Children, scenario_path: Path, fleet: str, duration_s: float, out: Path,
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
) -> FleetRun:
    """One real run; every process it starts is stopped before it returns."""
    from sitl_plant.testing import free_udp_base
    from swarm.errors import SwarmError
    from swarm.formation.scenario import load_scenario
    from swarm.recording.report import build_report

    scenario = load_scenario(scenario_path)
    fleet = fleet or f"bs{os.getpid()}_{n_agents}_{uuid.uuid4().hex[:6]}"
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    base = free_udp_base(2 * n_agents)
    ports = (base, base + n_agents)
    result = FleetRun(fleet=fleet, out=out, load_at_start=os.getloadavg()[0])
    children = _Children(logs)
    started = time.monotonic()
    with ProcessSampler(fleet) as sampler:
        try:
            if orchestrate == "launcher":
                _launcher(children, scenario_path, fleet, duration_s, out, ports,
                          startup_timeout_s + duration_s + 180)
            else:
                def measure_pss() -> None:
                    result.pss_mb = sampler.pss_mb()
                    result.tcp_per_agent = sampler.tcp_per_agent()

                _direct(
                    children, scenario_path, n_agents, fleet, duration_s, out, ports,
                    startup_timeout_s, result, measure_pss,
                )
        except SwarmError as exc:
            result.failure = str(exc)
        except Exception as exc:  # e.g. zenoh.ZError: a benchmark records it and goes on
            result.failure = f"{type(exc).__name__}: {exc}"
        finally:
            if orchestrate != "launcher":
                agents = [n for n in children.procs if n.startswith("agent")]
                children.stop(agents + ["plant"])
                children.stop(["recorder"])
            children.close()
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


# --- rows -----------------------------------------------------------------------------------


def _get(d: dict[str, Any], *path: str) -> Any:
    for key in path:
        if not isinstance(d, dict):
            return None
        d = d.get(key)  # type: ignore[assignment]
    return d


def scale_row(
    run: FleetRun, n_agents: int, rate_hz: float, duration_s: float, converge_tol_m: float,
    scenario_name: str, orchestrate: str,
) -> dict[str, Any]:
    rep, loop, win = run.report, run.report.get("loop", {}), run.window
    row: dict[str, Any] = {
        "benchmark": "scale",
        "agents": n_agents,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "scenario": scenario_name,
        "orchestrate": orchestrate,
        "fleet": run.fleet,
        "agents_reporting": loop.get("agents_reporting"),
        "rate_hz_min": loop.get("rate_hz_min"),
        "rate_hz_median": loop.get("rate_hz_median"),
        "deadline_miss_ratio": loop.get("deadline_miss_ratio"),
        "latency_ms": {"p50": run.latency.get("p50"), "p99": run.latency.get("p99")},
        "neighbour_age_ms": {"p50": _get(loop, "latency_ms", "p50"), "p99": _get(loop, "latency_ms", "p99")},
        "data_age_ms": loop.get("data_age_ms", {"p50": None, "p99": None}),
        "state_wire_latency_ms": loop.get("state_wire_latency_ms"),
        "compute_ms": loop.get("compute_ms"),
        "holding_reports": run.latency.get("holding_reports"),
        "agents_that_held": run.agents_holding,
        "agents_in_error": run.agents_in_error,
        "cpu_percent": win.get("cpu_percent"),
        "cpu_percent_total": win.get("cpu_percent_total"),
        "rss_mb": win.get("rss_mb"),
        "rss_mb_total": win.get("rss_mb_total"),
        "pss_mb": run.pss_mb or None,
        "pss_mb_total": sum(run.pss_mb.values()) if run.pss_mb else None,
        "tcp_connections_per_agent": run.tcp_per_agent,
        "machine_cpu_percent": win.get("machine_cpu_percent"),
        "other_cpu_percent": win.get("other_cpu_percent"),
        "busiest_process": win.get("busiest_process"),
        "recorder_gaps": _get(rep, "messages_total", "gaps"),
        "recorder_messages": _get(rep, "messages_total", "count"),
        "recorder_max_queue": _get(rep, "recorder", "max_queue"),
        "plant_counters": run.plant_counters,
        "steady_state_max_abs_error_m": _get(rep, "formation", "steady_state_max_abs_error_m"),
        "rms_error_m": _get(rep, "formation", "rms_error_m"),
        # The machine's stalls (swarm.recording.report): the error outside them, and what they explain.
        "steady_state_max_abs_error_m_outside_stalls": _get(
            rep, "formation", "machine_stalls", "steady_state_max_abs_error_m_outside"
        ),
        "machine_stalls": _get(rep, "formation", "machine_stalls"),
        "settling_time_s": _get(rep, "formation", "settling_time_s"),
        "startup_s": run.startup_s,
        "upload_attempts": run.upload_attempts,
        "wall_s": run.wall_s,
        "load_avg_1m": {"at_start": run.load_at_start, **(win.get("load_avg_1m") or {})},
        "cpu_samples": win.get("samples", 0),
        "failure": run.failure or None,
        "mission_started": bool(rep.get("t0_ns")),
        "warnings": rep.get("warnings", []),
    }
    _judge(row, n_agents, rate_hz, converge_tol_m)
    return row


def _judge(row: dict[str, Any], n_agents: int, rate_hz: float, tol_m: float) -> None:
    rate_min, miss = row["rate_hz_min"], row["deadline_miss_ratio"]
    err = row["steady_state_max_abs_error_m"]
    row["holds_rate"] = bool(
        row["agents_reporting"] == n_agents
        and rate_min is not None and rate_min >= 0.99 * rate_hz
        and miss is not None and miss < 0.01
    )
    # As swarm run judges it: outside the machine's stalls (swarm.commands.run.convergence_failure).
    from swarm.commands.run import convergence_failure

    form = {"steady_state_max_abs_error_m": err, "machine_stalls": row.get("machine_stalls")}
    row["converged"] = bool(err is not None and not convergence_failure(form, tol_m))
    row["ok"] = bool(row["holds_rate"] and row["converged"] and not row["failure"])


_MEDIAN_SKIP = {"agents", "rate_hz", "duration_s"}


def median_row(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The median over repeats of every numeric leaf (the first run's value for the rest)."""

    def merge(values: list[Any]) -> Any:
        first = values[0]
        if isinstance(first, dict):
            keys = dict.fromkeys(k for v in values if isinstance(v, dict) for k in v)
            return {k: merge([v.get(k) for v in values if isinstance(v, dict)]) for k in keys}
        nums = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
        if nums and len(nums) == len([v for v in values if v is not None]):
            return float(np.median(nums))
        return first

    out = {k: (runs[0][k] if k in _MEDIAN_SKIP else merge([r.get(k) for r in runs])) for k in runs[0]}
    out["failure"] = "; ".join(r["failure"] for r in runs if r.get("failure")) or None
    return out


def bench_config(
    n_agents: int,
    rate_hz: float,
    duration_s: float,
    *,
    repeat: int = 1,
    formation: str = "auto",
    orchestrate: str = "direct",
    warmup_s: float = 3.0,
    converge_tol_m: float = 0.1,
    startup_timeout_s: float = 300.0,
    runs_dir: Path | None = None,
    scenario_options: dict[str, Any] | None = None,
    fleet_prefix: str = "bs",
) -> dict[str, Any]:
    """One configuration (size x rate), repeated; returns its row (medians when repeat > 1)."""
    from swarm.formation.scenario import parse_scenario

    keep = runs_dir is not None
    base = Path(runs_dir) if keep else Path(tempfile.mkdtemp(prefix="bench_scale_"))
    runs = []
    try:
        for k in range(repeat):
            out = base / f"n{n_agents}_r{rate_hz:g}_{k}_{uuid.uuid4().hex[:4]}"
            out.mkdir(parents=True, exist_ok=True)
            text = scenario_text(
                n_agents, rate_hz, duration_s, formation=formation, **(scenario_options or {})
            )
            path = out / "scenario.toml"
            path.write_text(text)
            scenario = parse_scenario(text, path=path)
            if scenario.n_agents != n_agents or scenario.rate_hz != float(rate_hz):
                raise ValueError(f"{path}: {scenario.n_agents} agents at {scenario.rate_hz} Hz")
            run = run_fleet(
                path, n_agents, duration_s, out, orchestrate=orchestrate, warmup_s=warmup_s,
                startup_timeout_s=startup_timeout_s,
                fleet=f"{fleet_prefix}{os.getpid()}_{n_agents}_{uuid.uuid4().hex[:6]}",
            )
            runs.append(
                scale_row(run, n_agents, rate_hz, duration_s, converge_tol_m, scenario.name, orchestrate)
            )
            if keep:
                runs[-1]["run_dir"] = str(out)
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    if repeat == 1:
        return runs[0]
    row = median_row(runs)
    row["mission_started"] = any(r["mission_started"] for r in runs)
    _judge(row, n_agents, rate_hz, converge_tol_m)
    row["repeats"] = repeat
    row["runs"] = [
        {k: r[k] for k in ("fleet", "rate_hz_min", "deadline_miss_ratio", "latency_ms",
                           "cpu_percent_total", "steady_state_max_abs_error_m", "load_avg_1m",
                           "ok", "failure")}
        for r in runs
    ]
    return row


def largest_ok(rows: list[dict[str, Any]]) -> dict[str, int | None]:
    """Per rate: the largest fleet that holds the rate and converges."""
    out: dict[str, int | None] = {}
    for rate in sorted({r["rate_hz"] for r in rows}, reverse=True):
        good = [r["agents"] for r in rows if r["rate_hz"] == rate and r["ok"]]
        out[f"{rate:g}"] = max(good) if good else None
    return out


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The scale rows as a markdown table (failures shortened to their first 120 characters)."""
    head = (
        "| agents | rate Hz | rate min / median Hz | deadline miss | latency p50 / p99 ms |"
        " data age p50 / p99 ms | CPU total % (per agent, plant, recorder) | RSS / PSS total MB |"
        " machine CPU % (other) | load 1m | recorder gaps | ss max abs e m (outside stalls) | ok |"
    )
    lines = [head, "|" + " --- |" * (head.count("|") - 1)]
    for r in rows:
        g = r.get
        cpu = g("cpu_percent") or {}
        failure = g("failure") or ""
        lines.append(
            f"| {g('agents')} | {g('rate_hz'):g} | {_fmt(g('rate_hz_min'))} / {_fmt(g('rate_hz_median'))}"
            f" | {_fmt(g('deadline_miss_ratio'), 2)} | {_fmt(_get(r, 'latency_ms', 'p50'))} /"
            f" {_fmt(_get(r, 'latency_ms', 'p99'))} | {_fmt(_get(r, 'data_age_ms', 'p50'))} /"
            f" {_fmt(_get(r, 'data_age_ms', 'p99'))} | {_fmt(g('cpu_percent_total'))}"
            f" ({_fmt(_get(cpu, 'agent', 'median'))}, {_fmt(cpu.get('plant'))},"
            f" {_fmt(cpu.get('recorder'))}) | {_fmt(g('rss_mb_total'), 4)} / {_fmt(g('pss_mb_total'), 4)}"
            f" | {_fmt(g('machine_cpu_percent'))} ({_fmt(g('other_cpu_percent'))})"
            f" | {_fmt(_get(r, 'load_avg_1m', 'median'))} | {_fmt(g('recorder_gaps'))}"
            f" | {_fmt(g('steady_state_max_abs_error_m'))} ({_fmt(g('steady_state_max_abs_error_m_outside_stalls'))})"
            f" | {_fmt(g('ok'))}"
            + (f" ({failure[:120]}{'...' if len(failure) > 120 else ''})" if failure else "")
            + " |"
        )
    return "\n".join(lines)


def write_rows(path: Path, rows: list[dict[str, Any]], command: str, **extra: Any) -> Path:
    """{command, machine, results, ...extra} as JSON at path (like bench.common.write_results,
    but to any path, so a smoke test or a shortened run does not replace the real results)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps({"command": command, "machine": machine(), "results": rows, **extra}, indent=2)
    )
    return path


def stop_on_sigterm() -> None:
    """SIGTERM raises KeyboardInterrupt, so every run's `finally` stops the processes it
    started (they live in their own sessions: a signal to this process does not reach them)."""

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, interrupt)


def _csv(text: str, kind: type) -> list:
    return [kind(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="swarm bench scale", description=__doc__.split("\n")[0])
    p.add_argument("--agents", default="4,10,25,50,100", help="comma-separated fleet sizes")
    p.add_argument("--rate", default="50,20", help="comma-separated control rates, Hz")
    p.add_argument("--duration", type=float, default=30.0, help="mission seconds per run")
    p.add_argument("--repeat", type=int, default=1, help="runs per configuration (row = medians)")
    p.add_argument("--repeat-max-agents", type=int, default=None,
                   help="repeat only fleets up to this size (larger ones run once)")
    p.add_argument("--warmup", type=float, default=3.0, help="mission seconds before CPU counts")
    p.add_argument("--converge-tol", type=float, default=0.1, help="steady-state max |e| limit, m")
    p.add_argument("--startup-timeout", type=float, default=300.0,
                   help="seconds for every agent to come alive before the run counts as failed")
    p.add_argument("--formation", default="auto",
                   help="auto (paper square for 4, else Henneberg), henneberg, or a scenario file")
    p.add_argument("--omega", type=float, default=0.05, help="Henneberg: spin rate, rad/s")
    p.add_argument("--perturbation", type=float, default=0.5, help="Henneberg: initial offsets, m")
    p.add_argument("--seed", type=int, default=1, help="Henneberg: generator and initial seed")
    p.add_argument("--orchestrate", choices=("direct", "launcher"), default="direct",
                   help="direct: no monitor (default); launcher: `swarm run` (with the monitor)")
    p.add_argument("--keep-runs", type=Path, default=None, help="keep run directories here")
    p.add_argument("--skip-after-start-failure", action="store_true",
                   help="at a rate where a fleet could not even start its mission, record larger"
                   " fleets as skipped instead of running them")
    p.add_argument("--fleet-prefix", default="bs", help="fleet names start with this")
    p.add_argument("--results", type=Path, default=RESULTS / "scale.json", help="results file")
    p.add_argument("--json", action="store_true", help="one JSON object per configuration")
    args = p.parse_args(argv)
    sys.setswitchinterval(0.0005)
    stop_on_sigterm()
    rows = []
    options = {"seed": args.seed, "omega_rad_s": args.omega, "perturbation_m": args.perturbation}
    could_not_start: dict[float, int] = {}
    for n in _csv(args.agents, int):
        for rate in _csv(args.rate, float):
            if args.skip_after_start_failure and rate in could_not_start:
                row = {"benchmark": "scale", "agents": n, "rate_hz": rate, "skipped": True,
                       "failure": f"skipped: {could_not_start[rate]} agents could not start a"
                       f" mission at {rate:g} Hz", "ok": False}
                rows.append(row)
                emit(row, args.json)
                continue
            repeat = args.repeat
            if args.repeat_max_agents is not None and n > args.repeat_max_agents:
                repeat = 1
            row = bench_config(
                n, rate, args.duration, repeat=repeat, formation=args.formation,
                orchestrate=args.orchestrate, warmup_s=args.warmup,
                converge_tol_m=args.converge_tol, startup_timeout_s=args.startup_timeout,
                runs_dir=args.keep_runs, scenario_options=options, fleet_prefix=args.fleet_prefix,
            )
            rows.append(row)
            if row.get("mission_started") is False:
                could_not_start.setdefault(rate, n)
            if args.json:
                emit(row, True)
            else:
                print(markdown_table([row]).splitlines()[-1], flush=True)
            write_rows(args.results, rows, "swarm bench scale " + " ".join(argv),
                       largest_ok=largest_ok(rows), partial=True)
    best = largest_ok(rows)
    write_rows(args.results, rows, "swarm bench scale " + " ".join(argv), largest_ok=best)
    if not args.json:
        print(markdown_table(rows))
        print(f"largest fleet holding the rate and converging: {best}")
        print(f"results: {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
