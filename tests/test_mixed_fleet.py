"""A mixed fleet (2 PX4 + 2 ArduPilot Copter vehicles, scenario [agents] autopilot) flies the
paper square to the steady-state error of the all-PX4 fleet (paper_run), and replays exactly."""

from __future__ import annotations

import json
import subprocess

import pytest
from support import PY, REPO, free_port_base, machine_stalled_through, new_fleet

from swarm.recording.report import convergence_failure

pytestmark = pytest.mark.slow

MIXED = ["px4", "px4", "ardupilot", "ardupilot"]


def _outside_stalls(form: dict) -> float:
    """The steady-state max |e| the run is judged by: outside the machine's stalls when it had any."""
    stalls = form.get("machine_stalls") or {}
    outside = stalls.get("steady_state_max_abs_error_m_outside")
    return outside if stalls.get("count") and outside is not None else form["steady_state_max_abs_error_m"]


def _mixed_run(tmp_path):
    text = (REPO / "scenarios" / "paper_square.toml").read_text()
    assert text.count("\n[agents]\n") == 1
    scenario = tmp_path / "paper_square_mixed.toml"
    scenario.write_text(text.replace("\n[agents]\n", f"\n[agents]\nautopilot = {json.dumps(MIXED)}\n"))
    for attempt in (1, 2):  # as paper_run: once more if the machine stalled through the window
        out = tmp_path / f"run{attempt}"
        argv = [
            PY, "-m", "swarm", "run", str(scenario), "--out", str(out), "--duration", "14",
            "--fleet", new_fleet("mixed"),
            "--agent-port-base", str(free_port_base(8)), "--plant-port-base", str(free_port_base(8)),
        ]
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=240, cwd=REPO)
        if attempt == 1 and machine_stalled_through(out):
            continue
        return out, proc


def test_two_px4_and_two_ardupilot_fly_the_square_like_four_px4(paper_run, tmp_path):
    out, proc = _mixed_run(tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    plant_log = (out / "logs" / "plant.log").read_text()
    assert '"autopilots": ["px4", "px4", "ardupilot", "ardupilot"]' in plant_log
    for vehicle in (3, 4):  # the ArduPilot ones took off on NAV_TAKEOFF in GUIDED
        assert f"vehicle {vehicle}: mode GUIDED" in plant_log and f"vehicle {vehicle}: take-off to" in plant_log
    for vehicle in (1, 2):
        assert f"vehicle {vehicle}: mode OFFBOARD" in plant_log
    mixed = json.loads((out / "report.json").read_text())["formation"]
    px4 = json.loads((paper_run.out / "report.json").read_text())["formation"]
    assert not convergence_failure(mixed, 0.05), convergence_failure(mixed, 0.05)
    assert not convergence_failure(px4, 0.05), convergence_failure(px4, 0.05)
    a, b = _outside_stalls(mixed), _outside_stalls(px4)
    print(f"steady-state max |e| mixed {a:.4f} m, all-PX4 {b:.4f} m (stalls: mixed "
          f"{mixed['machine_stalls']['count']}, all-PX4 {px4['machine_stalls']['count']})")
    assert abs(a - b) < 0.01, f"mixed {a:.4f} m vs all-PX4 {b:.4f} m"
    verify = subprocess.run(
        [PY, "-m", "swarm", "replay", str(out / "run.mcap"), "--verify"],
        capture_output=True, text=True, timeout=240, cwd=REPO,
    )
    assert verify.returncode == 0 and "verify: PASS" in verify.stdout, verify.stdout[-3000:] + verify.stderr[-2000:]
    assert "max |diff| 0 m/s" in verify.stdout
