"""A mixed fleet (2 PX4 + 2 ArduPilot Copter vehicles, scenario [agents] autopilot) flies the
paper square to the steady-state error of the all-PX4 fleet, and replays exactly.

Both runs are in lockstep simulated time (paper_lockstep_run is the all-PX4 one), so the
comparison is of the raw maxima: no stall of the machine can bend either run.
"""

from __future__ import annotations

import json
import subprocess

import pytest
from support import PY, REPO, free_port_base, new_fleet, replay_verifies

from swarm.recording.report import convergence_failure

pytestmark = pytest.mark.slow

MIXED = ["px4", "px4", "ardupilot", "ardupilot"]


def _mixed_run(tmp_path):
    text = (REPO / "scenarios" / "paper_square.toml").read_text()
    assert text.count("\n[agents]\n") == 1
    scenario = tmp_path / "paper_square_mixed.toml"
    scenario.write_text(text.replace("\n[agents]\n", f"\n[agents]\nautopilot = {json.dumps(MIXED)}\n"))
    out = tmp_path / "run"
    base = free_port_base(8)
    argv = [
        PY, "-m", "swarm", "run", str(scenario), "--lockstep", "--out", str(out), "--duration", "14",
        "--fleet", new_fleet("mixed"), "--agent-port-base", str(base), "--plant-port-base", str(base + 4),
    ]
    return out, subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO)


@pytest.mark.lockstep
def test_two_px4_and_two_ardupilot_fly_the_square_like_four_px4(paper_lockstep_run, tmp_path):
    out, proc = _mixed_run(tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    plant_log = (out / "logs" / "plant.log").read_text()
    assert '"autopilots": ["px4", "px4", "ardupilot", "ardupilot"]' in plant_log
    for vehicle in (3, 4):  # the ArduPilot ones took off on NAV_TAKEOFF in GUIDED
        assert f"vehicle {vehicle}: mode GUIDED" in plant_log and f"vehicle {vehicle}: take-off to" in plant_log
    for vehicle in (1, 2):
        assert f"vehicle {vehicle}: mode OFFBOARD" in plant_log
    assert paper_lockstep_run.returncode == 0, paper_lockstep_run.stderr[-3000:]
    mixed = json.loads((out / "report.json").read_text())["formation"]
    px4 = json.loads((paper_lockstep_run.out / "report.json").read_text())["formation"]
    assert not convergence_failure(mixed, 0.05), convergence_failure(mixed, 0.05)
    assert not convergence_failure(px4, 0.05), convergence_failure(px4, 0.05)
    a, b = mixed["steady_state_max_abs_error_m"], px4["steady_state_max_abs_error_m"]
    print(f"steady-state max |e| (raw, lockstep) mixed {a:.6f} m, all-PX4 {b:.6f} m")
    assert abs(a - b) < 0.01, f"mixed {a:.4f} m vs all-PX4 {b:.4f} m"
    assert "max |diff| 0 m/s" in replay_verifies(out / "run.mcap")
