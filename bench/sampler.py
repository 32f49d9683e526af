"""Sampling a fleet's processes: CPU time, memory, the machine's load (psutil), every second.

The processes of a fleet are found by `--fleet <fleet>` in their command line, so the sampler
needs no pids from whoever started them (swarm run, the fleet runner, a test).
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import psutil

__all__ = ["ProcessSampler"]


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

    def __init__(self, fleet: str, interval_s: float = 1.0, also: str | None = None) -> None:
        """also: a command-line argument that marks one more process of the run (the router's
        --listen endpoint: a router serves any fleet, so it has no --fleet)."""
        self.fleet = fleet
        self.also = also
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
            if _in_fleet(cmdline, self.fleet) or (self.also is not None and self.also in cmdline):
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
                print(f"bench sampler: {exc}", file=sys.stderr)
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

    def threads_per_agent(self) -> dict[str, float] | None:
        """Threads of each agent process right now, {median, max}."""
        counts = []
        for proc, role in list(self._known.values()):
            if not role.startswith("agent"):
                continue
            try:
                counts.append(proc.num_threads())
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
