"""`swarm bench <name> [options]`: run one benchmark; results go to bench/results/<name>.json.

    swarm bench machine     the scheduling floor: how late a bare 50 Hz sleep loop wakes
    swarm bench transport   state latency/CPU with 4, 25, 100 publishers; Zenoh/MAVLink floors
    swarm bench design      design time 100..10,000 agents; one-process simulation speed
    swarm bench plant       SITL plant: vehicles per core at full telemetry rate
    swarm bench agent       per-agent CPU/memory at 50 Hz, data-age distribution
    swarm bench recorder    recorder throughput, MB per agent-minute
    swarm bench scale       multi-process runs over fleet sizes and rates
    swarm bench fidelity    sim continuous vs sim sampled vs distributed run
    swarm bench faults      kills, hangs, 20% loss, 50 ms delay on real fleets (times, errors)
    swarm bench lockstep    lockstep runs of 4, 25, 100 agents: real-time factor, error vs sampled sim
    swarm bench quick       a few-minute subset of all of the above (`make bench`)
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["main", "BENCHMARKS"]

BENCHMARKS = {
    "machine": "bench.bench_machine",
    "transport": "bench.bench_transport",
    "design": "bench.bench_design",
    "plant": "bench.bench_plant",
    "agent": "bench.bench_agent",
    "recorder": "bench.bench_recorder",
    "scale": "bench.bench_scale",
    "fidelity": "bench.bench_fidelity",
    "faults": "bench.bench_faults",
    "lockstep": "bench.bench_lockstep",
    "quick": "bench.quick",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHMARKS:
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    module = importlib.import_module(BENCHMARKS[argv[0]])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
