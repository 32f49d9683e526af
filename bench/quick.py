"""Quick: a few-minute subset of every benchmark (`make bench`), one results file.

Not a benchmark of its own: part of the runner (like bench/cli.py, which dispatches to the
benchmarks' `main`), it calls the benchmarks' measurement functions with small sizes.

    transport  4 publishers x 50 Hz for 3 s; raw Zenoh and MAVLink round-trip floors
               (bench.bench_transport)
    design     per-agent design for 100 and 1,000 agents, the kernel method for 25 and 50,
               simulation speed of the paper's square and of 100 agents (bench.bench_design)
    recorder   writer alone, MB per agent-minute, a real recorder with 20 agents for 3 s
               (bench.bench_recorder)
    scale      4 agents (the paper's square) at 50 Hz for 15 s, no monitor (bench.bench_scale)
    fidelity   the paper's square: sim continuous, sim sampled at 50 Hz, swarm run
               (bench.bench_fidelity)
Every row names its benchmark; a benchmark that fails gives a row with its error and the
others still run (exit code 1).

    swarm bench quick [--only transport,design,...] [--json]
Writes bench/results/quick.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.common import RESULTS, emit, stop_on_sigterm, write_rows

__all__ = ["main", "PARTS"]


def _transport() -> list[dict[str, Any]]:
    from bench.bench_transport import bench_fanin, bench_floor

    return [bench_fanin(4, 3.0)] + bench_floor()


def _design() -> list[dict[str, Any]]:
    from bench import bench_design as bd

    rows = [bd.time_design(n, 2, "per_agent") for n in (100, 1000)]
    rows += [bd.time_design(n, 2, "kernel") for n in (25, 50)]
    rows += [bd.time_simulation(4, mode, 10.0) for mode in ("continuous", "sampled")]
    rows.append(bd.time_simulation(100, "sampled", 10.0))
    for row in rows:
        row.setdefault("benchmark", "design" if "method" in row else "simulation")
    return rows


def _recorder() -> list[dict[str, Any]]:
    from bench import bench_recorder as br

    return [br.bench_writer(20_000), br.bench_size_direct(), br.bench_throughput(20, 3.0)]


def _scale() -> list[dict[str, Any]]:
    from bench.bench_scale import bench_config

    return [bench_config(4, 50.0, 15.0)]


def _fidelity() -> list[dict[str, Any]]:
    from bench.bench_fidelity import bench_fidelity
    from swarm.formation.scenario import bundled

    return bench_fidelity(bundled("paper_square.toml"), 50.0)


PARTS: dict[str, Callable[[], list[dict[str, Any]]]] = {
    "transport": _transport,
    "design": _design,
    "recorder": _recorder,
    "scale": _scale,
    "fidelity": _fidelity,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="swarm bench quick", description=__doc__.split("\n")[0])
    p.add_argument("--only", default=",".join(PARTS), help=f"comma-separated subset of {', '.join(PARTS)}")
    p.add_argument("--results", type=Path, default=RESULTS / "quick.json", help="results file")
    p.add_argument("--json", action="store_true", help="one JSON object per configuration")
    args = p.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    unknown = [n for n in names if n not in PARTS]
    if unknown:
        p.error(f"unknown part(s) {', '.join(unknown)} (have {', '.join(PARTS)})")
    sys.setswitchinterval(0.0005)
    stop_on_sigterm()
    rows: list[dict[str, Any]] = []
    failed = 0
    started = time.monotonic()
    for name in names:
        part_start = time.monotonic()
        load = os.getloadavg()[0]
        try:
            part_rows = PARTS[name]()
        except Exception as exc:  # one broken benchmark must not hide the others' results
            failed += 1
            part_rows = [{"benchmark": name, "error": f"{type(exc).__name__}: {exc}"}]
            traceback.print_exc(file=sys.stderr)
        for row in part_rows:
            row = {"part": name, **row}
            row.setdefault("load_avg_1m", load)
            rows.append(row)
            emit(row, args.json)
        if not args.json:
            print(f"-- {name}: {time.monotonic() - part_start:.1f} s", flush=True)
    write_rows(args.results, rows, "swarm bench quick " + " ".join(argv),
               wall_s=time.monotonic() - started)
    if not args.json:
        print(f"results: {args.results} ({time.monotonic() - started:.0f} s)")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
