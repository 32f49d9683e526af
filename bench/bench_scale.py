"""Scale: real multi-process runs over fleet sizes and control rates (not a test).

Each configuration is one real run on this machine by the fleet runner (bench.fleet: the
recorder, the SITL plant and one agent process per vehicle as `swarm run` starts them, the
mission driven by one-shot ground station commands, no live monitor). `--orchestrate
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
fewer than 1 % of its control ticks missed their deadline; it "converges" as `swarm run` judges
it (swarm.recording.report.convergence_failure with --converge-tol).

    swarm bench scale [--agents 4,10,25,50,100] [--rate 50,20] [--duration 30] [--repeat 1] [--json]
Writes bench/results/scale.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any

from bench.common import RESULTS, csv, emit, stop_on_sigterm, write_rows
from bench.fleet import TOPOLOGIES, FleetRun, run_fleet, scenario_text
from bench.tables import get, largest_ok, median_row, scale_table

__all__ = ["main", "REQUIRED_KEYS", "bench_config", "scale_row"]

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
    # issue 14
    "topology",
    "floor_deadline_miss_ratio",
    "cpu_percent_agent_median",
    "rss_mb_agent_median",
    "pss_mb_total",
    "threads_agent_median",
    "startup_s",
    "steady_state_max_abs_error_outside_stalls_m",
)


def floor_deadline_miss_ratio(rate_hz: float, seconds: float = 10.0, loops: int = 2) -> float:
    """The machine's scheduling floor at this rate, measured now (bench.bench_machine: `loops`
    bare sleep loops as separate processes): the median of their deadline-miss ratios."""
    import io
    import statistics
    from contextlib import redirect_stdout

    from bench.bench_machine import bench_machine

    with redirect_stdout(io.StringIO()):
        rows = bench_machine(seconds, loops, rate_hz, True)
    return float(statistics.median(r["deadline_miss_ratio"] for r in rows if "loop" in r))


def _median_of(d: dict[str, Any] | None, *path: str) -> float | None:
    v: Any = d
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    return v


def scale_row(
    run: FleetRun, n_agents: int, rate_hz: float, duration_s: float, converge_tol_m: float,
    scenario_name: str, orchestrate: str, topology: str = "peer",
    floor_miss: float | None = None,
) -> dict[str, Any]:
    rep, loop, win = run.report, run.report.get("loop", {}), run.window
    row: dict[str, Any] = {
        "benchmark": "scale",
        "agents": n_agents,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "scenario": scenario_name,
        "orchestrate": orchestrate,
        "topology": topology,
        "fleet": run.fleet,
        "agents_reporting": loop.get("agents_reporting"),
        "rate_hz_min": loop.get("rate_hz_min"),
        "rate_hz_median": loop.get("rate_hz_median"),
        "deadline_miss_ratio": loop.get("deadline_miss_ratio"),
        "floor_deadline_miss_ratio": floor_miss,
        "cpu_percent_agent_median": _median_of(win, "cpu_percent", "agent", "median"),
        "rss_mb_agent_median": _median_of(win, "rss_mb", "agent", "median"),
        "threads_agent_median": _median_of(run.threads_per_agent, "median"),
        "latency_ms": {"p50": run.latency.get("p50"), "p99": run.latency.get("p99")},
        "neighbour_age_ms": {"p50": get(loop, "latency_ms", "p50"), "p99": get(loop, "latency_ms", "p99")},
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
        "recorder_gaps": get(rep, "messages_total", "gaps"),
        "recorder_messages": get(rep, "messages_total", "count"),
        "recorder_max_queue": get(rep, "recorder", "max_queue"),
        "plant_counters": run.plant_counters,
        "steady_state_max_abs_error_m": get(rep, "formation", "steady_state_max_abs_error_m"),
        "rms_error_m": get(rep, "formation", "rms_error_m"),
        # The machine's stalls (swarm.recording.report): the error outside them, and what they explain.
        "steady_state_max_abs_error_m_outside_stalls": get(
            rep, "formation", "machine_stalls", "steady_state_max_abs_error_m_outside"
        ),
        "machine_stalls": get(rep, "formation", "machine_stalls"),
        "settling_time_s": get(rep, "formation", "settling_time_s"),
        "steady_state_max_abs_error_outside_stalls_m": get(
            rep, "formation", "machine_stalls", "steady_state_max_abs_error_m_outside"
        ),
        "startup_s": run.running_s,  # first agent launched .. every agent running (start acked)
        "agents_alive_s": run.agents_startup_s,
        "launch_to_all_alive_s": run.startup_s,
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


def _meets_targets(row: dict[str, Any], n_agents: int, rate_hz: float) -> bool:
    """Issue 14's targets: rate >= 0.95 x nominal, misses <= floor + 1 point, error < 0.05 m
    outside stalls, no recorder gaps, nobody out of control."""
    miss, floor = row.get("deadline_miss_ratio"), row.get("floor_deadline_miss_ratio")
    err = row.get("steady_state_max_abs_error_outside_stalls_m")
    if err is None:
        err = row.get("steady_state_max_abs_error_m")
    return bool(
        row.get("agents_reporting") == n_agents
        and row.get("rate_hz_min") is not None and row["rate_hz_min"] >= 0.95 * rate_hz
        and miss is not None and miss <= (floor or 0.0) + 0.01
        and err is not None and err < 0.05
        and row.get("recorder_gaps") == 0
        and not row.get("agents_that_held") and not row.get("agents_in_error")
        and not row.get("failure")
    )


def _judge(row: dict[str, Any], n_agents: int, rate_hz: float, tol_m: float) -> None:
    rate_min, miss = row["rate_hz_min"], row["deadline_miss_ratio"]
    err = row["steady_state_max_abs_error_m"]
    row["holds_rate"] = bool(
        row["agents_reporting"] == n_agents
        and rate_min is not None and rate_min >= 0.99 * rate_hz
        and miss is not None and miss < 0.01
    )
    # As swarm run judges it: outside the machine's stalls (swarm.recording.report.convergence_failure).
    from swarm.recording.report import convergence_failure

    form = {"steady_state_max_abs_error_m": err, "machine_stalls": row.get("machine_stalls")}
    row["converged"] = bool(err is not None and not convergence_failure(form, tol_m))
    row["ok"] = bool(row["holds_rate"] and row["converged"] and not row["failure"])
    row["meets_issue14_targets"] = _meets_targets(row, n_agents, rate_hz)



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
    topology: str = "peer",
    floor_miss: float | None = None,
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
                topology=topology,
            )
            runs.append(
                scale_row(run, n_agents, rate_hz, duration_s, converge_tol_m, scenario.name,
                          orchestrate, topology, floor_miss)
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
    p.add_argument("--topology", choices=TOPOLOGIES, default="peer",
                   help="peer (default): multicast scouting on lo (full mesh); router: clients of one"
                   " `swarm router`; peer-router: peers connected to a router, no multicast")
    p.add_argument("--floor-seconds", type=float, default=10.0,
                   help="seconds of the scheduling-floor measurement at the start, per rate (0: skip)")
    p.add_argument("--results", type=Path, default=RESULTS / "scale.json", help="results file")
    p.add_argument("--json", action="store_true", help="one JSON object per configuration")
    args = p.parse_args(argv)
    sys.setswitchinterval(0.0005)
    stop_on_sigterm()
    rows = []
    options = {"seed": args.seed, "omega_rad_s": args.omega, "perturbation_m": args.perturbation}
    could_not_start: dict[float, int] = {}
    total = len(csv(args.agents, int)) * len(csv(args.rate, float))
    floors: dict[float, float | None] = {}
    for rate in csv(args.rate, float):
        floors[rate] = (floor_deadline_miss_ratio(rate, args.floor_seconds)
                        if args.floor_seconds > 0 else None)
        print(f"swarm bench scale: scheduling floor at {rate:g} Hz: deadline-miss ratio"
              f" {floors[rate]}", file=sys.stderr, flush=True)
    for n in csv(args.agents, int):
        for rate in csv(args.rate, float):
            # Which configuration runs and how many remain (stderr: the tables stay on stdout).
            print(f"swarm bench scale: [{len(rows) + 1}/{total}] {n} agents at {rate:g} Hz,"
                  f" {total - len(rows) - 1} after it", file=sys.stderr, flush=True)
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
                topology=args.topology, floor_miss=floors[rate],
            )
            print(f"swarm bench scale: {n} agents at {rate:g} Hz ({args.topology}): deadline-miss"
                  f" ratio {row.get('deadline_miss_ratio')} (floor {floors[rate]}), agent CPU"
                  f" {row.get('cpu_percent_agent_median')} %, RSS {row.get('rss_mb_agent_median')} MB,"
                  f" threads {row.get('threads_agent_median')}, startup {row.get('startup_s')} s",
                  file=sys.stderr, flush=True)
            rows.append(row)
            if row.get("mission_started") is False:
                could_not_start.setdefault(rate, n)
            if args.json:
                emit(row, True)
            else:
                print(scale_table([row]).splitlines()[-1], flush=True)
            write_rows(args.results, rows, "swarm bench scale " + " ".join(argv),
                       largest_ok=largest_ok(rows), partial=True)
    best = largest_ok(rows)
    write_rows(args.results, rows, "swarm bench scale " + " ".join(argv), largest_ok=best)
    if not args.json:
        print(scale_table(rows))
        print(f"largest fleet holding the rate and converging: {best}")
        print(f"results: {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
