"""Shared helpers of the benchmarks: paths, percentiles, printing rows, results files, SIGTERM."""

from __future__ import annotations

import json
import os
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "PY",
    "REPO",
    "RESULTS",
    "csv",
    "emit",
    "machine",
    "percentiles",
    "stop_on_sigterm",
    "write_results",
    "write_rows",
]

PY = sys.executable
REPO = Path(__file__).resolve().parents[1]  # the working directory of the processes started
RESULTS = Path(__file__).resolve().parent / "results"


def percentiles(values, ps=(50, 99)) -> dict[str, float]:
    arr = np.asarray(list(values), dtype=float)
    if arr.size == 0:
        return {f"p{p}": float("nan") for p in ps}
    return {f"p{p}": float(np.percentile(arr, p)) for p in ps}


def machine() -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }


def emit(row: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(row), flush=True)
    else:
        print("  ".join(f"{k}={_short(v)}" for k, v in row.items()), flush=True)


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_short(x)}" for k, x in v.items()) + "}"
    return str(v)


def write_results(name: str, rows: list[dict[str, Any]], command: str) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"command": command, "machine": machine(), "results": rows}, indent=2))
    return path


def write_rows(path: Path, rows: list[dict[str, Any]], command: str, **extra: Any) -> Path:
    """{command, machine, results, ...extra} as JSON at path (like write_results, but to any
    path, so a smoke test or a shortened run does not replace the real results)."""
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


def csv(text: str, kind: type) -> list:
    """Comma-separated values, e.g. csv("4,10,25", int) == [4, 10, 25]."""
    return [kind(x) for x in text.split(",") if x.strip()]
