"""Shared fixtures: a fleet name per test, child processes that are always cleaned up (process
groups stopped on teardown, even on failure), and one real `swarm run` of the paper's square.
The helpers behind them live in support.py."""

from __future__ import annotations

import os
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from support import (
    LOCKSTEP_RUN_S,
    PY,
    REPO,
    Procs,
    RunResult,
    free_port_base,
    lockstep_swarm_run,
    machine_stalled_through,
    new_fleet,
    start_compose_prepare,
    stop_compose_prepare,
)

from swarm.net.session import SCOUTING_ENV


def pytest_configure(config: pytest.Config) -> None:
    """This pytest session's peers scout in a multicast group of their own (unless the
    environment names one: scripts/test_lanes.py gives each lane its own), so that fleets
    started by other test sessions, or by anyone else on the machine, never mesh with ours."""
    os.environ.setdefault(SCOUTING_ENV, f"224.0.0.224:{7450 + os.getpid() % 500}")


def _container_run(item: pytest.Item) -> bool:
    return item.path.name == "test_compose.py" and item.get_closest_marker("slow") is not None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """test_compose's container runs go last, so their background preparation has the whole
    suite's time."""
    items.sort(key=_container_run)  # stable: every other test keeps its order


def pytest_collection_finish(session: pytest.Session) -> None:
    """When the suite holds test_compose's container runs (not skipped), their preparation
    (podman, the images: support.start_compose_prepare) starts now, in the background."""
    runs = [
        item for item in session.items
        if _container_run(item) and not any(m.args and m.args[0] for m in item.iter_markers("skipif"))
    ]
    if runs and not session.config.option.collectonly:
        start_compose_prepare(Path(tempfile.mkdtemp(prefix="compose_prepare_")))


def pytest_sessionfinish(session: pytest.Session) -> None:
    stop_compose_prepare()


@pytest.fixture
def fleet() -> str:
    """A fleet name no other test uses (tests can run side by side)."""
    return new_fleet()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    with Procs(tmp_path) as group:
        yield group


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory) -> RunResult:
    """One real multi-process `swarm run` of the paper's square (plant, 4 agents, recorder,
    ground station), 14 s of mission; several test modules read its run directory. Real time:
    judged with a tolerance no freeze of the machine can break (test_launcher.REAL_TIME_TOL_M).

    Run again, once, when the machine stalled through most of the steady-state window (the
    run says "nothing to judge"): that run measured the machine, not the fleet."""
    for attempt in (1, 2):
        out = tmp_path_factory.mktemp("paper_run")
        fleet = new_fleet("run")
        agent_base = free_port_base(8)
        plant_base = free_port_base(8)
        argv = [
            PY, "-m", "swarm", "run", str(REPO / "scenarios" / "paper_square.toml"),
            "--out", str(out), "--duration", "14", "--fleet", fleet, "--converge-tol", "0.25",
            "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base),
        ]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=240, cwd=REPO)
        if attempt == 1 and machine_stalled_through(out):
            print("paper_run: the machine stalled through most of the window; running it again")
            continue
        return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)
    raise AssertionError("unreachable")


@pytest.fixture(scope="session")
def paper_lockstep_run(tmp_path_factory) -> RunResult:
    """The same `swarm run` of the paper's square in lockstep simulated time (issue 15): the
    plant steps only when every agent sent its tick, so a busy or frozen machine cannot bend
    the run, and its accuracy is judged on the raw maximum (no stall exclusion, no retry)."""
    out = tmp_path_factory.mktemp("paper_lockstep_run")
    return lockstep_swarm_run(REPO / "scenarios" / "paper_square.toml", out, LOCKSTEP_RUN_S)
