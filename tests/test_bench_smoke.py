"""Smoke test of the benchmarks: the CLIs answer --help, and one tiny scale configuration (the
paper's square, 4 agents, 2 s, low take-off altitude) prints a JSON row with the required keys.
Timings are measured by the benchmarks, never asserted here."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import psutil
import pytest
from support import PY, REPO, new_fleet

pytestmark = pytest.mark.slow

# The contract for `swarm bench scale --json` rows.
REQUIRED_KEYS = (
    "agents", "rate_hz", "rate_hz_min", "deadline_miss_ratio", "latency_ms", "data_age_ms",
    "cpu_percent_total", "rss_mb_total", "recorder_gaps", "steady_state_max_abs_error_m",
)


@pytest.mark.parametrize("name", ["machine", "scale", "fidelity", "faults", "quick"])
def test_help(name: str) -> None:
    done = subprocess.run(
        [PY, "-m", "swarm", "bench", name, "--help"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert f"swarm bench {name}" in done.stdout


def _kill_fleet(prefix: str) -> None:
    """Any process left with our fleet prefix in its command line (only if the bench failed)."""
    for proc in psutil.process_iter(["pid", "cmdline"]):
        if any(arg.startswith(prefix) for arg in proc.info["cmdline"] or []):
            try:
                os.kill(proc.info["pid"], signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_tiny_scale_run_prints_required_keys(tmp_path: Path) -> None:
    scenario = tmp_path / "square_low.toml"
    text = (REPO / "scenarios" / "paper_square.toml").read_text()
    scenario.write_text(text.replace("altitude_m = 10.0", "altitude_m = 2.0"))
    prefix = new_fleet("smk")
    results = tmp_path / "scale.json"
    argv = [PY, "-m", "swarm", "bench", "scale", "--agents", "4", "--rate", "50"]
    argv += ["--duration", "2", "--warmup", "0.5", "--formation", str(scenario)]
    argv += ["--fleet-prefix", prefix, "--results", str(results), "--json"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)  # the bench stops its own children on SIGTERM
        out, err = proc.communicate(timeout=30)
        pytest.fail(f"bench scale did not finish: {err[-2000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        _kill_fleet(prefix)
    assert proc.returncode == 0, err[-2000:]
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert len(rows) == 1, out
    row = rows[0]
    missing = [k for k in REQUIRED_KEYS if k not in row]
    assert not missing, f"missing keys {missing} in {row}"
    assert row["agents"] == 4 and row["rate_hz"] == 50.0
    assert row["failure"] is None, row["failure"]
    assert set(row["latency_ms"]) >= {"p50", "p99"} and set(row["data_age_ms"]) >= {"p50", "p99"}
    assert row["agents_reporting"] == 4
    saved = json.loads(results.read_text())
    assert saved["results"][0]["fleet"] == row["fleet"] and saved["command"].startswith("swarm bench scale")
