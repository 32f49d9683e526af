"""The machine's scheduling floor: how late a bare periodic sleep loop wakes up.

Every process of a run is such a loop (the agents at the control rate, the plant at its step
rate), so this is the lateness no code of ours can beat. `--loops N` runs N separate
processes at once (nothing else: no Zenoh, no numpy work), each sleeping to absolute 50 Hz
deadlines; a row per loop (lateness, the share of ticks more than half a period late: the agents'
deadline-miss ratio of a loop that does nothing) plus `coincident_stalls`, the stalls > 60 ms that every loop saw at
the same moment (the whole machine was descheduled, not one process).

    swarm bench machine [--seconds 30] [--loops 2] [--rate 50] [--json]
Writes bench/results/machine.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any

import numpy as np

from bench.common import emit, write_results

__all__ = ["main", "lateness_loop", "STALL_S"]

STALL_S = 0.06  # three 50 Hz periods: what the report calls a machine stall


def lateness_loop(seconds: float, rate_hz: float) -> list[tuple[int, float]]:
    """(deadline wall ns, lateness s) of every tick of a loop sleeping to absolute deadlines."""
    period = 1.0 / rate_hz
    out = []
    t = time.monotonic()
    offset_ns = time.time_ns() - int(t * 1e9)
    for _ in range(int(seconds * rate_hz)):
        t += period
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        out.append((int(t * 1e9) + offset_ns, time.monotonic() - t))
    return out


def _child(seconds: float, rate_hz: float) -> None:
    json.dump(lateness_loop(seconds, rate_hz), sys.stdout)


def bench_machine(seconds: float, loops: int, rate_hz: float, as_json: bool) -> list[dict[str, Any]]:
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "bench.bench_machine", "--child", str(seconds), str(rate_hz)],
            stdout=subprocess.PIPE,
        )
        for _ in range(loops)
    ]
    series = [json.loads(p.communicate(timeout=seconds + 60)[0]) for p in procs]
    rows = []
    stall_times: list[list[int]] = []
    for k, ticks in enumerate(series, start=1):
        late = np.array([x for _t, x in ticks])
        stalls = [t for t, x in ticks if x > STALL_S]
        stall_times.append(stalls)
        row = {
            "benchmark": "machine",
            "loop": k,
            "rate_hz": rate_hz,
            "seconds": seconds,
            "lateness_ms": {
                "p50": float(np.percentile(late, 50) * 1e3),
                "p99": float(np.percentile(late, 99) * 1e3),
                "max": float(late.max() * 1e3),
            },
            # What the agents call a missed deadline: a tick more than half a period late.
            "deadline_miss_ratio": float(np.mean(late > 0.5 / rate_hz)),
            "stalls_over_60ms": len(stalls),
            "stalls_per_minute": len(stalls) * 60.0 / seconds,
        }
        rows.append(row)
        emit(row, as_json)
    # A stall of every loop within one period of each other: the machine, not a process.
    first, *others = stall_times
    coincident = sum(
        1 for t in first if all(any(abs(t - u) < 1e9 / rate_hz for u in o) for o in others)
    )
    row = {"benchmark": "machine", "loops": loops, "coincident_stalls": coincident,
           "stalls_in_loop_1": len(first)}
    rows.append(row)
    emit(row, as_json)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        _child(float(argv[1]), float(argv[2]))
        return 0
    p = argparse.ArgumentParser(prog="swarm bench machine", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--loops", type=int, default=2, help="concurrent loop processes")
    p.add_argument("--rate", type=float, default=50.0, help="loop rate, Hz")
    p.add_argument("--json", action="store_true", help="one JSON object per row")
    args = p.parse_args(argv)
    rows = bench_machine(args.seconds, args.loops, args.rate, args.json)
    path = write_results("machine", rows, "swarm bench machine " + " ".join(argv))
    print(f"-> {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
