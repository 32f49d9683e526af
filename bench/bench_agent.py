"""Agent processes in a real run: CPU and memory per agent, data age and loop timing.

Starts the SITL plant and one agent process per scenario agent (the test harness of
tests/harness.py: the same processes `swarm run` starts), uploads the scenario's
configurations at the requested control rate, takes off, starts, and measures over a window
after a warm-up:
  - per agent: CPU % of one core (psutil, user + system) and resident memory (MB);
  - from every control report: data age (oldest input at the control instant, before
    extrapolation), compute time (state read to setpoint sent), period jitter, deadline misses;
  - from the plant's truth: the formation's max |e| over the window, the number of plant
    stalls (> 3 telemetry periods without a frame) and the 1-minute load average: context for
    the timing on a shared box.

    python -m bench.bench_agent [--scenario scenarios/paper_square.toml] [--rates 50] [--seconds 20] [--json]
Results: bench/results/agent.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from bench.common import emit, percentiles, write_results  # noqa: E402

__all__ = ["main", "bench_rate"]


def _cpu_s(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def bench_rate(scenario: Path, rate_hz: float, seconds: float, warmup_s: float = 3.0) -> dict:
    from conftest import Procs
    from harness import FleetHarness, formation_metrics, plan_configs

    with tempfile.TemporaryDirectory(prefix="bench_agent_") as tmp:
        procs = Procs(Path(tmp))
        try:
            fleet = f"bagent{int(time.time() * 1000) % 10**8}"
            configs = {
                i: msgspec.structs.replace(cfg, rate_hz=rate_hz)
                for i, cfg in plan_configs(scenario, fleet).items()
            }
            with FleetHarness(procs, scenario=scenario, configs=configs, fleet=fleet) as run:
                run.start_plant()
                run.start_agents()
                run.wait_state("waiting_config")
                run.upload()
                run.takeoff()
                t0 = run.start()
                run.wait_mission_time(warmup_s)
                agents = {i: psutil.Process(p.pid) for i, p in run.agents.items()}
                plant = psutil.Process(run.plant.pid)
                cpu0 = {i: _cpu_s(p) for i, p in agents.items()}
                plant0 = _cpu_s(plant)
                wall0 = time.monotonic()
                run.wait_mission_time(warmup_s + seconds)
                wall = time.monotonic() - wall0
                cpu = {i: 100.0 * (_cpu_s(p) - cpu0[i]) / wall for i, p in agents.items()}
                plant_cpu = 100.0 * (_cpu_s(plant) - plant0) / wall
                rss = {i: p.memory_info().rss / 2**20 for i, p in agents.items()}
                threads = {i: p.num_threads() for i, p in agents.items()}
                reports = [
                    r for r in run.controls()
                    if r.t_s is not None and warmup_s <= r.t_s <= warmup_s + seconds
                ]
                frames = run.truth()
                metrics = formation_metrics(
                    frames, run.edges(), run.scaling(), t0, (warmup_s, warmup_s + seconds)
                )
                load = os.getloadavg()
        finally:
            procs.close()
    age_ms = [1e3 * r.timing.data_age_s for r in reports]
    compute_ms = [1e3 * r.timing.compute_s for r in reports]
    jitter_ms = [1e3 * abs(r.timing.jitter_s) for r in reports if r.timing.period_s > 0]
    misses = sum(r.timing.deadline_missed for r in reports)
    return {
        "scenario": scenario.stem,
        "agents": len(cpu),
        "rate_hz": rate_hz,
        "seconds": round(wall, 2),
        "cpu_percent_per_agent": {"mean": float(np.mean(list(cpu.values()))), "max": max(cpu.values())},
        "rss_mb_per_agent": {"mean": float(np.mean(list(rss.values()))), "max": max(rss.values())},
        "threads_per_agent": max(threads.values()),
        "plant_cpu_percent": plant_cpu,
        "reports": len(reports),
        "report_rate_hz_per_agent": len(reports) / wall / max(len(cpu), 1),
        "data_age_ms": percentiles(age_ms, (50, 90, 99)),
        "compute_ms": percentiles(compute_ms, (50, 99)),
        "period_jitter_ms": percentiles(jitter_ms, (50, 99)),
        "deadline_miss_ratio": misses / max(len(reports), 1),
        "holding_ticks": sum(r.holding for r in reports),
        "formation_max_abs_error_m": metrics.raw_steady_state_max_abs_error_m,
        "plant_stalls_over_60ms": metrics.plant_stalls,
        "load_average_1min": load[0],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="swarm bench agent", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "paper_square.toml")
    parser.add_argument("--rates", default="50", help="comma-separated control rates, Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per rate")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    rows = []
    for rate in (float(r) for r in args.rates.split(",")):
        row = bench_rate(args.scenario, rate, args.seconds)
        emit(row, args.json)
        rows.append(row)
    path = write_results("agent", rows, "python -m bench.bench_agent " + " ".join(argv or sys.argv[1:]))
    if not args.json:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
