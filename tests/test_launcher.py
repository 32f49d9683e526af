"""`swarm run` end to end: real processes, a real run directory, and a clean Ctrl-C."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import psutil
import pytest
from conftest import PY, REPO, free_port_base, new_fleet, wait_for

pytestmark = pytest.mark.slow


@pytest.mark.load_sensitive
def test_run_converges_and_writes_the_run_directory(paper_run):
    assert paper_run.returncode == 0, paper_run.stderr + paper_run.stdout
    out = paper_run.out
    for name in ("run.mcap", "report.json", "formation.png"):
        assert (out / name).stat().st_size > 0, name
    logs = {p.stem for p in (out / "logs").glob("*.log")}
    assert {"recorder", "plant", "agent1", "agent2", "agent3", "agent4", "ground"} <= logs
    codes = json.loads((out / "logs" / "exit_codes.json").read_text())
    assert all(code == 0 for code in codes.values()), codes
    report = json.loads((out / "report.json").read_text())
    assert report["agents"] == 4
    assert report["formation"]["steady_state_max_abs_error_m"] < 0.05
    ang = report["formation"]["angular_velocity_rad_s"]
    # constant mu_omega under scaling spins at w / (1 + s(t)) (NOTES.md item 7): compare means
    assert ang["measured"] == pytest.approx(ang["expected_mean"], rel=0.02)
    assert "converged" in paper_run.stdout


def _fleet_processes(fleet: str) -> list[psutil.Process]:
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        try:
            if fleet in " ".join(proc.info["cmdline"] or []):
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def test_sigint_leaves_no_process_behind(tmp_path):
    fleet = new_fleet("int")
    argv = [
        PY, "-m", "swarm.cli", "run", str(REPO / "scenarios" / "paper_square.toml"),
        "--out", str(tmp_path / "run"), "--duration", "60", "--fleet", fleet,
        "--agent-port-base", str(free_port_base(8)), "--plant-port-base", str(free_port_base(8)),
    ]
    launcher = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        # Interrupt once the mission is under way (the ground station process exists).
        wait_for(
            lambda: any("ground_station" in " ".join(p.cmdline()) for p in _fleet_processes(fleet)),
            90, "the ground station to start",
        )
        time.sleep(2.0)
        assert len(_fleet_processes(fleet)) >= 7
        launcher.send_signal(signal.SIGINT)
        launcher.wait(60)
        assert launcher.returncode == 130
        wait_for(lambda: not _fleet_processes(fleet), 10, "every child of the run to exit")
    finally:
        if launcher.poll() is None:
            launcher.kill()
        for proc in _fleet_processes(fleet):
            proc.kill()
