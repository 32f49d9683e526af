"""Lockstep: the real-time factor of deterministic multi-process runs (not a test).

Each configuration is one `swarm run SCENARIO --lockstep --speed max` (recorder, lockstep SITL
plant, one agent process per vehicle, the ground station scheduling the mission before sim time
moves), and the same scenario and initial condition through `swarm sim --mode sampled`, the
offline prediction of the sampled loop. Scenarios as in `swarm bench scale`: the paper's square
for 4 agents, a generated minimally rigid (Henneberg) spinning formation for more.

Per configuration: the real-time factor (sim span / wall span of the plant's clock samples,
report.json "lockstep"), the wall time of the whole run, the lockstep run's steady-state max |e|
(raw: no stall exclusion, there are none on the sim timeline) against the sampled sim's, and the
vehicles the barrier dropped (none expected).

    swarm bench lockstep [--agents 4,25,100] [--duration 20] [--rate 50] [--json] [--results FILE]
Writes bench/results/lockstep.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from bench.common import RESULTS, csv, emit, stop_on_sigterm, write_rows
from bench.fleet import scenario_text

__all__ = ["main", "lockstep_row"]


def _swarm(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "swarm", *argv], capture_output=True, text=True, timeout=timeout_s
    )


def lockstep_row(n_agents: int, rate_hz: float, duration_s: float, work: Path) -> dict[str, Any]:
    scen = work / f"lockstep-{n_agents}.toml"
    scen.write_text(scenario_text(n_agents, rate_hz, duration_s))
    out = work / f"run-{n_agents}"
    # Below the kernel's ephemeral range (32768..): 100 agents' Zenoh sessions bind ephemeral
    # ports, which would otherwise collide with the vehicles' fixed ones.
    base = 20000 + (uuid.uuid4().int % 25) * 500
    started = time.monotonic()
    run = _swarm(
        ["run", str(scen), "--lockstep", "--speed", "max", "--out", str(out),
         "--agent-port-base", str(base), "--plant-port-base", str(base + 200)],
        timeout_s=60 * 60,
    )
    wall_s = time.monotonic() - started
    row: dict[str, Any] = {"agents": n_agents, "rate_hz": rate_hz, "duration_s": duration_s,
                           "run_wall_s": round(wall_s, 1), "exit_code": run.returncode}
    try:
        report = json.loads((out / "report.json").read_text())
    except (OSError, ValueError) as exc:
        row["failure"] = f"no report: {exc}; {run.stderr.strip().splitlines()[-1:]}"
        return row
    lockstep = report.get("lockstep") or {}
    form = report.get("formation") or {}
    row.update(
        real_time_factor=lockstep.get("real_time_factor"),
        sim_span_s=lockstep.get("sim_span_s"),
        wall_span_s=lockstep.get("wall_span_s"),
        dropped_vehicles=lockstep.get("dropped_vehicles"),
        steady_state_max_abs_error_m=form.get("steady_state_max_abs_error_m"),
    )
    sim_out = work / f"sim-{n_agents}"
    sim = _swarm(["sim", str(scen), "--mode", "sampled", "--out", str(sim_out)], timeout_s=600)
    if sim.returncode == 0:
        sim_form = json.loads((sim_out / "report.json").read_text())["formation"]
        row["sampled_sim_steady_state_max_abs_error_m"] = sim_form.get("steady_state_max_abs_error_m")
        a, b = row["steady_state_max_abs_error_m"], row["sampled_sim_steady_state_max_abs_error_m"]
        if a is not None and b is not None:
            row["difference_m"] = abs(a - b)
    if run.returncode != 0:
        row["failure"] = (run.stderr.strip().splitlines() or [""])[-1]
    return row


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="swarm bench lockstep", description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default="4,25,100", help="fleet sizes (default 4,25,100)")
    parser.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (default 50)")
    parser.add_argument("--duration", type=float, default=20.0, help="mission seconds (default 20)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--results", type=Path, default=RESULTS / "lockstep.json")
    args = parser.parse_args(argv)
    stop_on_sigterm()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        for n in csv(args.agents, int):
            row = lockstep_row(n, args.rate, args.duration, Path(tmp))
            emit(row, args.json)
            rows.append(row)
    command = "swarm bench lockstep " + " ".join(argv)
    path = write_rows(args.results, rows, command.strip())
    print(f"results: {path}")
    return 0 if all(r.get("exit_code") == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
