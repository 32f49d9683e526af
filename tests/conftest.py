"""Shared fixtures: a fleet name per test, free UDP port ranges, and child processes that are
always cleaned up (process groups killed on teardown, even on failure)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def new_fleet(prefix: str = "t") -> str:
    return f"{prefix}{os.getpid()}_{uuid.uuid4().hex[:6]}"


@pytest.fixture
def fleet() -> str:
    """A fleet name no other test uses (tests can run side by side)."""
    return new_fleet()


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port_base(count: int, lo: int = 20000, hi: int = 60000) -> int:
    """A base port such that base..base+count-1 are free UDP ports on loopback right now."""
    import random

    rng = random.Random(uuid.uuid4().int)
    for _ in range(200):
        base = rng.randrange(lo, hi - count)
        if all(_udp_free(base + i) for i in range(count)):
            return base
    raise RuntimeError(f"no free range of {count} UDP ports")


class Procs:
    """Starts child processes in their own process groups; kills them all on close()."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.children: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "wb")
        full_env = dict(os.environ)
        full_env["PYTHONUNBUFFERED"] = "1"
        if env:
            full_env.update(env)
        proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=REPO,
            env=full_env,
            start_new_session=True,
        )
        log.close()
        self.children.append((name, proc))
        return proc

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5)
        return proc.returncode

    def close(self) -> None:
        for _name, proc in reversed(self.children):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGCONT)
                except ProcessLookupError:
                    pass
                self.stop(proc, timeout_s=3.0)


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    group = Procs(tmp_path)
    try:
        yield group
    finally:
        group.close()


def wait_for(cond: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.02) -> object:
    """Poll cond() until truthy; fail the test naming what was awaited."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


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


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory) -> RunResult:
    """One real multi-process `swarm run` of the paper's square (plant, 4 agents, recorder,
    ground station), 14 s of mission; several test modules read its run directory.

    Run again, once, when the machine stalled through most of the steady-state window (the
    run says "nothing to judge"): that run measured the machine, not the fleet."""
    for attempt in (1, 2):
        out = tmp_path_factory.mktemp("paper_run")
        fleet = new_fleet("run")
        agent_base = free_port_base(8)
        plant_base = free_port_base(8)
        argv = [
            PY, "-m", "swarm", "run", str(REPO / "scenarios" / "paper_square.toml"),
            "--out", str(out), "--duration", "14", "--fleet", fleet,
            "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base),
        ]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=240, cwd=REPO)
        if attempt == 1 and _machine_stalled_through(out):
            print("paper_run: the machine stalled through most of the window; running it again")
            continue
        return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)
    raise AssertionError("unreachable")


def _machine_stalled_through(out: Path) -> bool:
    try:
        form = json.loads((out / "report.json").read_text())["formation"]
    except (OSError, ValueError, KeyError):
        return False
    stalls = form.get("machine_stalls") or {}
    raw = form.get("steady_state_max_abs_error_m")
    return raw is not None and raw >= 0.05 and stalls.get("excluded_fraction", 0.0) >= 0.5
