"""Agent processes in a real run: CPU and memory per agent, data age and loop timing.

One real run of the scenario at the requested control rate by the fleet runner (bench.fleet:
the SITL plant, the recorder and one agent process per scenario agent as `swarm run` starts
them, the mission driven by one-shot ground station commands), measured over a window after a
warm-up (mission time warmup .. warmup + seconds):
  - per agent: CPU % of one core (psutil, user + system) and resident memory (MB), the
    processes found by their `--fleet`; threads, counted mid-mission;
  - from every recorded control report in the window: data age (oldest input at the control
    instant, before extrapolation), compute time (state read to setpoint sent), period
    jitter, deadline misses, holding ticks;
  - from the recorded truth: the formation's max |e| over the window, the number of plant
    stalls (> 3 telemetry periods without a frame) and the 1-minute load average: context for
    the timing on a shared box.

    swarm bench agent [--scenario scenarios/paper_square.toml] [--rates 50] [--seconds 20] [--json]
Results: bench/results/agent.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import csv, emit, percentiles, write_results
from bench.fleet import FleetRun, run_fleet, scenario_text
from bench.tables import get

__all__ = ["main", "bench_rate"]

PLANT_STALL_S = 0.06  # three 50 Hz telemetry periods without a truth frame


def _window_metrics(mcap: Path, window_s: tuple[float, float]) -> dict[str, Any]:
    """The control reports and the truth of a recorded run, over a mission-time window."""
    from swarm.recording.report import edge_geometry
    from swarm.recording.rundata import iter_control_heads, load_run

    lo, hi = window_s
    reports = [c for c in iter_control_heads(mcap) if c.t_s is not None and lo <= c.t_s <= hi]
    run = load_run(mcap)
    geo = edge_geometry(run)
    err = None
    if geo is not None:
        inside = (geo.t >= lo) & (geo.t <= hi)
        if inside.any():
            err = float(np.abs(geo.errors[inside]).max())
    in_window = (run.truth_t >= lo) & (run.truth_t <= hi)
    stamps = np.sort(run.truth_stamp_ns[in_window])
    stalls = int(np.sum(np.diff(stamps) > PLANT_STALL_S * 1e9)) if stamps.size > 1 else 0
    return {"reports": reports, "max_abs_error_m": err, "plant_stalls": stalls}


def _row(scenario: Path, n_agents: int, rate_hz: float, seconds: float, run: FleetRun,
         measured: dict[str, Any]) -> dict[str, Any]:
    reports = measured["reports"]
    cpu = get(run.window, "cpu_percent") or {}
    rss = get(run.window, "rss_mb") or {}
    agent_cpu, agent_rss = cpu.get("agent") or {}, rss.get("agent") or {}
    age_ms = [1e3 * r.timing.data_age_s for r in reports]
    compute_ms = [1e3 * r.timing.compute_s for r in reports]
    jitter_ms = [1e3 * abs(r.timing.jitter_s) for r in reports if r.timing.period_s > 0]
    misses = sum(r.timing.deadline_missed for r in reports)
    return {
        "scenario": scenario.stem,
        "agents": n_agents,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "cpu_percent_per_agent": {
            "mean": agent_cpu["total"] / n_agents if agent_cpu else None,
            "max": agent_cpu.get("max"),
        },
        "rss_mb_per_agent": {
            "mean": agent_rss["total"] / n_agents if agent_rss else None,
            "max": agent_rss.get("max"),
        },
        "threads_per_agent": get(run.threads_per_agent or {}, "max"),
        "plant_cpu_percent": cpu.get("plant"),
        "reports": len(reports),
        "report_rate_hz_per_agent": len(reports) / seconds / max(n_agents, 1),
        "data_age_ms": percentiles(age_ms, (50, 90, 99)),
        "compute_ms": percentiles(compute_ms, (50, 99)),
        "period_jitter_ms": percentiles(jitter_ms, (50, 99)),
        "deadline_miss_ratio": misses / max(len(reports), 1),
        "holding_ticks": sum(r.holding for r in reports),
        "formation_max_abs_error_m": measured["max_abs_error_m"],
        "plant_stalls_over_60ms": measured["plant_stalls"],
        "load_average_1min": os.getloadavg()[0],
        "failure": run.failure or None,
    }


def bench_rate(scenario: Path, rate_hz: float, seconds: float, warmup_s: float = 3.0) -> dict:
    """One run of the scenario at rate_hz, measured over [warmup_s, warmup_s + seconds]."""
    from swarm.formation.scenario import load_scenario

    n_agents = load_scenario(scenario).n_agents
    with tempfile.TemporaryDirectory(prefix="bench_agent_") as tmp:
        out = Path(tmp)
        path = out / "scenario.toml"
        mission_s = warmup_s + seconds
        path.write_text(scenario_text(n_agents, rate_hz, mission_s, formation=str(scenario.resolve())))
        fleet = f"bagent{int(time.time() * 1000) % 10**8}_{uuid.uuid4().hex[:4]}"
        run = run_fleet(path, n_agents, mission_s, out / "run", warmup_s=warmup_s, fleet=fleet)
        mcap = out / "run" / "run.mcap"
        measured = (
            _window_metrics(mcap, (warmup_s, mission_s))
            if mcap.exists()
            else {"reports": [], "max_abs_error_m": None, "plant_stalls": None}
        )
        return _row(scenario, n_agents, rate_hz, seconds, run, measured)


def main(argv: list[str] | None = None) -> int:
    from swarm.formation.scenario import bundled

    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="swarm bench agent", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, default=bundled("paper_square.toml"))
    parser.add_argument("--rates", default="50", help="comma-separated control rates, Hz")
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per rate")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    rows = []
    for rate in csv(args.rates, float):
        row = bench_rate(args.scenario, rate, args.seconds)
        emit(row, args.json)
        rows.append(row)
    path = write_results("agent", rows, "swarm bench agent " + " ".join(argv))
    if not args.json:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
