"""Shared test helpers: paths, fleet names, free ports, `wait_for`, process groups, and the result
of a real `swarm run`. Test modules import them (`from support import ...`); conftest.py keeps
the fixtures only. tests/ is on sys.path (pytest puts the rootdir conftest's folder there)."""

from __future__ import annotations

import json
import os
import random
import re
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from swarm.process import DEFAULT_GRACE_S, Child, ProcessGroup, start, stop_all

__all__ = [
    "REPO",
    "PY",
    "Child",
    "Procs",
    "RunResult",
    "compose_prepared",
    "free_port_base",
    "machine_stalled_through",
    "new_fleet",
    "plant_sim_s",
    "replay_verifies",
    "start_compose_prepare",
    "stop_compose_prepare",
    "wait_for",
]

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def new_fleet(prefix: str = "t") -> str:
    """A fleet name no other test uses (tests can run side by side)."""
    return f"{prefix}{os.getpid()}_{uuid.uuid4().hex[:6]}"


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port_base(count: int, lo: int = 20000, hi: int = 32700) -> int:
    """A base port such that base..base+count-1 are free UDP ports on loopback right now.

    Below Linux's ephemeral range (32768-60999): a port picked there can be handed to any
    socket bound to port 0 (a Zenoh link, a resolver) before the test's process binds it (seen
    in a clean-clone run of 2026-12-22: an agent refused its port as taken)."""
    rng = random.Random(uuid.uuid4().int)
    for _ in range(200):
        base = rng.randrange(lo, hi - count)
        if all(_udp_free(base + i) for i in range(count)):
            return base
    raise RuntimeError(f"no free range of {count} UDP ports")


def wait_for(cond: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02) -> object:
    """Poll cond() until truthy; fail the test naming what was awaited."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Procs(ProcessGroup):
    """A test's children (swarm.process.ProcessGroup): run from the repository, logs in the
    test's directory, every one stopped (CONT, TERM, grace, KILL) on close, even on failure."""

    def __init__(self, log_dir: Path, grace_s: float = DEFAULT_GRACE_S) -> None:
        super().__init__(log_dir, cwd=REPO, grace_s=grace_s)


class RunResult:
    """A finished `swarm run` (shared by the tests that inspect a real distributed run)."""

    def __init__(self, out: Path, returncode: int, stdout: str, stderr: str, fleet: str) -> None:
        self.out = out
        self.returncode = returncode
        self.stdout = stdout
        self.stderr = stderr
        self.fleet = fleet

    @property
    def mcap(self) -> Path:
        return self.out / "run.mcap"


# The mission seconds of the shared paper_lockstep_run (conftest); test_agent's runs match it.
LOCKSTEP_RUN_S = 14.0


def lockstep_swarm_run(
    scenario: Path, out: Path, duration_s: float, prefix: str = "lrun", agents: int = 4
) -> RunResult:
    """One `swarm run SCENARIO --lockstep` (its own fleet name and ports for up to `agents`
    agents) into `out`: a whole multi-process run in simulated time, which a busy or frozen
    machine cannot bend."""
    fleet = new_fleet(prefix)
    base = free_port_base(2 * agents)
    argv = [
        PY, "-m", "swarm", "run", str(scenario), "--lockstep", "--out", str(out),
        "--duration", f"{duration_s:g}", "--fleet", fleet,
        "--agent-port-base", str(base), "--plant-port-base", str(base + agents),
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO)
    return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)


def replay_verifies(mcap: Path, timeout_s: float = 300) -> str:
    """`swarm replay MCAP --verify` of a recorded run: asserts it exits 0 with "verify: PASS"
    and returns its stdout (for further checks such as the largest difference)."""
    proc = subprocess.run(
        [PY, "-m", "swarm", "replay", str(mcap), "--verify"],
        cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "verify: PASS" in proc.stdout, proc.stdout[-3000:]
    return proc.stdout


def plant_sim_s(procs: Procs, name: str = "plant") -> float:
    """A lockstep plant's latest sim time (s since the epoch) from its status lines (0 before
    the first)."""
    found = re.findall(r'"sim_s": ([0-9.]+)', procs.log(name))
    return float(found[-1]) if found else 0.0


_compose_prepare: Child | None = None


def start_compose_prepare(log_dir: Path) -> None:
    """scripts/compose_test.py --prepare in the background (podman, base image, wheels, image):
    on a fresh machine that is ~2 minutes, mostly downloads and unpacking, spent while the
    first tests run. test_compose waits for it (compose_prepared) before its own runs. Under
    nice: the real-time tests running meanwhile get the cores first."""
    global _compose_prepare
    if _compose_prepare is None:
        log_dir.mkdir(parents=True, exist_ok=True)
        _compose_prepare = start(
            ["nice", "-n", "10", PY, str(REPO / "scripts" / "compose_test.py"), "--prepare", "--out", str(log_dir)],
            name="compose-prepare", log=log_dir / "prepare.log", cwd=REPO,
        )


def compose_prepared(timeout_s: float = 900) -> None:
    """Wait for the background preparation (if the suite started one); fail with its log if it failed."""
    if _compose_prepare is None:
        return
    code = _compose_prepare.wait(timeout_s)
    assert code == 0, f"compose_test.py --prepare exited {code}:\n{_compose_prepare.log()[-4000:]}"


def stop_compose_prepare() -> None:
    if _compose_prepare is not None and _compose_prepare.alive():
        stop_all([_compose_prepare])


def machine_stalled_through(out: Path) -> bool:
    """A run whose steady-state window the machine stalled through for the most part (its
    report says "nothing to judge"): it measured the machine, not the fleet."""
    try:
        form = json.loads((out / "report.json").read_text())["formation"]
    except (OSError, ValueError, KeyError):
        return False
    stalls = form.get("machine_stalls") or {}
    raw = form.get("steady_state_max_abs_error_m")
    return raw is not None and raw >= 0.05 and stalls.get("excluded_fraction", 0.0) >= 0.5
