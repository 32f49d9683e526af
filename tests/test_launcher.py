"""`swarm run` end to end: real processes, a real run directory, and a clean Ctrl-C."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import psutil
import pytest
from harness import STRICT
from support import PY, REPO, free_port_base, new_fleet, wait_for

from swarm.recording.report import convergence_failure

pytestmark = pytest.mark.slow

# What a real-time run must hold on any day of this VM (a 170 ms freeze while the square breathes
# costs ~0.09 m); conftest's paper_run and the secure run below are judged with it by `swarm run`
# too (--converge-tol).
REAL_TIME_TOL_M = 0.25


@pytest.mark.lockstep
def test_lockstep_run_converges_on_the_raw_maximum(paper_lockstep_run):
    """The accuracy of a whole run, judged where the machine cannot bend it: in lockstep."""
    run = paper_lockstep_run
    assert run.returncode == 0, run.stderr + run.stdout
    report = json.loads((run.out / "report.json").read_text())
    form = report["formation"]
    print(f"lockstep: steady-state max |e| {form['steady_state_max_abs_error_m']:.5f} m, {report['lockstep']}")
    assert form["steady_state_max_abs_error_m"] < 0.05  # raw: no stall exclusion
    assert not (form.get("machine_stalls") or {}).get("count")
    ang = form["angular_velocity_rad_s"]
    assert ang["measured"] == pytest.approx(ang["expected_mean"], rel=0.02)
    assert report["lockstep"]["real_time_factor"] > 0
    assert "converged" in run.stdout


def test_run_converges_and_writes_the_run_directory(paper_run):
    """The real-time whole run (the default): the run directory, every process's clean exit and
    the motion, with a tolerance no freeze of this VM can break (the accuracy is judged in
    lockstep above, and in tests/test_agent.py)."""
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
    form = report["formation"]
    stalls = form["machine_stalls"]
    print(f"steady-state max |e| {form['steady_state_max_abs_error_m']:.4f} m, machine stalls {stalls}")
    assert not convergence_failure(form, REAL_TIME_TOL_M), convergence_failure(form, REAL_TIME_TOL_M)
    if STRICT:  # `make acceptance`, on a quiet machine: the raw maximum to the paper's 0.05 m
        assert form["steady_state_max_abs_error_m"] < 0.05 and stalls["excluded_fraction"] < 0.5
    ang = report["formation"]["angular_velocity_rad_s"]
    # constant mu_omega under scaling spins at w / (1 + s(t)) (docs/paper-notes.md item 7):
    # compare means
    assert ang["measured"] == pytest.approx(ang["expected_mean"], rel=0.03)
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
        PY, "-m", "swarm", "run", str(REPO / "scenarios" / "paper_square.toml"),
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


def test_an_earlier_run_in_out_is_refused_before_anything_starts(tmp_path):
    """A run directory already holding a run would mix two runs (the recorder does not
    overwrite run.mcap: it writes run.1.mcap, and the report would read the old file)."""
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "run.mcap").write_bytes(b"an earlier run")
    (out / "logs" / "agent1.log").write_text("old\n")
    fleet = new_fleet("ow")
    argv = [PY, "-m", "swarm", "run", str(REPO / "scenarios" / "paper_square.toml"), "--out", str(out), "--fleet", fleet]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0
    assert f"--out {out} holds an earlier run (" in done.stderr and "run.mcap" in done.stderr
    assert "--overwrite" in done.stderr
    assert (out / "run.mcap").read_bytes() == b"an earlier run"  # nothing lost
    assert not _fleet_processes(fleet)
    # --overwrite clears exactly the earlier run's files before starting (checked here without
    # starting a fleet: the helper the launcher uses).
    from swarm.commands.run import _prepare_out

    (out / "notes.txt").write_text("mine\n")
    _prepare_out(out, overwrite=True)
    assert sorted(p.name for p in out.rglob("*")) == ["logs", "notes.txt"]


def test_secure_tls_run_flies_through_the_acl_router_with_signed_mavlink(tmp_path):
    """`swarm run --secure --tls`: every process is an authenticated TLS client of one router
    enforcing the ACL, and every agent signs MAVLink to its vehicle; the fleet still flies."""
    out = tmp_path / "run"
    fleet = new_fleet("sec")
    argv = [
        PY, "-m", "swarm", "run", str(REPO / "scenarios" / "paper_square.toml"),
        "--secure", "--tls", "--router-port", str(free_port_base(1)),
        "--out", str(out), "--duration", "10", "--fleet", fleet, "--converge-tol", str(REAL_TIME_TOL_M),
        "--agent-port-base", str(free_port_base(8)), "--plant-port-base", str(free_port_base(8)),
    ]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:] + done.stdout[-2000:]
    assert not _fleet_processes(fleet)
    codes = json.loads((out / "logs" / "exit_codes.json").read_text())
    assert "router" in codes and all(code == 0 for code in codes.values()), codes
    report = json.loads((out / "report.json").read_text())
    assert report["formation"]["machine_stalls"]["steady_state_max_abs_error_m_outside"] < REAL_TIME_TOL_M
    # Signed: the plant counted no signature failures and accepted the agents' setpoints.
    plant_log = (out / "logs" / "plant.log").read_text()
    last = json.loads(plant_log.rsplit("PLANT_STATUS ", 1)[1].splitlines()[0])
    assert last["signature_failures"] == 0 and last["counters"]["setpoints_accepted"] > 1000, last
    ready = json.loads(plant_log.split("PLANT_READY ", 1)[1].splitlines()[0])
    assert ready["signing"] is True


def test_convergence_is_judged_outside_the_machines_stalls():
    def form(raw, outside=None, count=0, fraction=0.0, allowance=0.0, longest=0.0):
        return {"steady_state_max_abs_error_m": raw, "machine_stalls": {
            "count": count, "steady_state_max_abs_error_m_outside": outside, "excluded_fraction": fraction,
            "freeze_allowance_m": allowance, "longest_s": longest}}

    assert convergence_failure(form(0.05), 0.1) == ""
    assert "0.15 m, tolerance 0.1 m" in convergence_failure(form(0.15), 0.1)
    # The CI case: a 157 ms freeze took the raw maximum to 0.106 m, 0.016 m outside it.
    assert convergence_failure(form(0.106, 0.016, 10, 0.2, 0.2, 0.157), 0.1) == ""
    assert "outside the machine's stalls" in convergence_failure(form(0.2, 0.15, 10, 0.2, 0.5, 0.2), 0.1)
    assert "longest freeze (200 ms) explains" in convergence_failure(form(0.9, 0.02, 3, 0.1, 0.2, 0.2), 0.1)
    assert "nothing to judge" in convergence_failure(form(0.15, 0.01, 40, 0.6, 0.1, 0.1), 0.1)
    assert "no steady-state error" in convergence_failure({"steady_state_max_abs_error_m": None}, 0.1)
