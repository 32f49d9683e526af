"""Lockstep simulated time (issue 15): the plant owns sim time, so a run is the same run on a quiet
or a busy machine, agrees with the sampled simulation, and survives a dead or a hung agent.

Multi-process runs: slow, run them under the shared lock.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from support import (
    PY,
    REPO,
    Procs,
    RunResult,
    free_port_base,
    new_fleet,
    plant_sim_s,
    replay_verifies,
    wait_for,
)

from swarm.clock import SIM_EPOCH_NS
from swarm.messages import ControlReport, FleetCommand, TruthFrame, decode
from swarm.recording.mcap_io import iter_messages

pytestmark = pytest.mark.slow

SCENARIO = REPO / "scenarios" / "paper_square.toml"
DURATION_S = 20.0
# The lockstep run differs from `swarm sim --mode sampled` only by what MAVLink carries: homes
# snapped onto the 1e-7 degree grid of HOME_POSITION (< 1 cm at the start, which the law
# removes), float32 positions and velocities in LOCAL_POSITION_NED and the setpoints
# (~1e-6 m at 10 m). Measured: steady-state max |e| 0.00225 m vs the sim's 0.00203 m.
SIM_AGREEMENT_M = 0.002


def _swarm_run(out: Path, *extra: str) -> RunResult:
    fleet = new_fleet("ls")
    base = free_port_base(8)
    argv = [
        PY, "-m", "swarm", "run", str(SCENARIO), "--lockstep", "--out", str(out), "--fleet", fleet,
        "--agent-port-base", str(base), "--plant-port-base", str(base + 4), *extra,
    ]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=900)
    return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)


def _mission(mcap: Path, duration_s: float = DURATION_S):
    """(t0, {stamp: positions} of the truth, {(agent, stamp): command}) over [t0, t0 + duration]."""
    t0 = None
    truth: dict[int, list[tuple[float, ...]]] = {}
    controls: dict[tuple[int, int], tuple[float, ...]] = {}
    for topic, _log, _pub, data in iter_messages(mcap):
        if topic.endswith("/plant/truth"):
            f = decode(data, TruthFrame)
            truth[f.stamp_ns] = [tuple(v.position) for v in f.vehicles]
        elif topic.endswith("/control"):
            r = decode(data, ControlReport)
            controls[(r.agent_id, r.stamp_ns)] = tuple(r.command_body_m_s)
        elif topic.endswith("/cmd"):
            c = decode(data, FleetCommand)
            if c.kind == "start" and t0 is None:
                t0 = c.t0_ns
    assert t0 is not None, f"{mcap}: no start command"
    end = t0 + int(duration_s * 1e9)
    truth = {k: v for k, v in truth.items() if t0 <= k <= end}
    controls = {k: v for k, v in controls.items() if t0 <= k[1] <= end}
    return t0, truth, controls


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def quiet_run(tmp_path_factory) -> RunResult:
    run = _swarm_run(tmp_path_factory.mktemp("lockstep") / "quiet")
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    return run


@pytest.fixture(scope="module")
def busy_run(tmp_path_factory) -> RunResult:
    """The same run with both cores kept busy by two CPU-bound processes (always killed)."""
    burners = [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(2)]
    try:
        run = _swarm_run(tmp_path_factory.mktemp("lockstep") / "busy")
    finally:
        for b in burners:
            b.kill()
        for b in burners:
            b.wait()
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    return run


@pytest.mark.lockstep
def test_two_runs_are_identical_frame_by_frame_even_on_a_busy_machine(quiet_run, busy_run):
    t0_a, truth_a, ctl_a = _mission(quiet_run.mcap)
    t0_b, truth_b, ctl_b = _mission(busy_run.mcap)
    assert t0_a == t0_b
    assert (t0_a - SIM_EPOCH_NS) % 20_000_000 == 0  # on the lockstep grid
    # One truth frame per 20 ms step over the whole mission, the same instants in both runs.
    assert len(truth_a) == int(DURATION_S * 50) + 1
    assert sorted(truth_a) == sorted(truth_b)
    differing = [k for k in truth_a if truth_a[k] != truth_b[k]]
    assert not differing, f"truth differs at {len(differing)} frames, first at {differing[0] - t0_a} ns"
    # Every agent's command at every tick, bit for bit.
    assert len(ctl_a) == 4 * int(DURATION_S * 50)
    assert sorted(ctl_a) == sorted(ctl_b)
    differing_c = [k for k in ctl_a if ctl_a[k] != ctl_b[k]]
    assert not differing_c, f"commands differ at {len(differing_c)} ticks, first {differing_c[0]}"
    for run in (quiet_run, busy_run):
        form = _report(run.out)["formation"]
        assert form["steady_state_max_abs_error_m"] < 0.05  # the raw maximum: no stall exclusion
        assert not (form.get("machine_stalls") or {}).get("count")
    # The stop is scheduled at t0 + duration (FleetCommand.at_ns): the reports agree too.
    form_a, form_b = _report(quiet_run.out)["formation"], _report(busy_run.out)["formation"]
    for key in ("steady_state_max_abs_error_m", "rms_error_m", "final_max_abs_error_m", "settling_time_s"):
        assert form_a[key] == form_b[key], key


@pytest.mark.lockstep
def test_lockstep_agrees_with_the_sampled_simulation(quiet_run, tmp_path):
    out = tmp_path / "sim"
    proc = subprocess.run(
        [PY, "-m", "swarm", "sim", str(SCENARIO), "--mode", "sampled", "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    sim = _report(out)["formation"]
    run = _report(quiet_run.out)["formation"]
    ss_sim, ss_run = sim["steady_state_max_abs_error_m"], run["steady_state_max_abs_error_m"]
    print(f"steady-state max |e|: lockstep {ss_run:.6f} m, sampled sim {ss_sim:.6f} m")
    assert abs(ss_run - ss_sim) <= SIM_AGREEMENT_M
    assert abs(run["final_max_abs_error_m"] - sim["final_max_abs_error_m"]) <= SIM_AGREEMENT_M
    assert abs(run["rms_error_m"] - sim["rms_error_m"]) <= SIM_AGREEMENT_M


@pytest.mark.lockstep
def test_report_gives_the_real_time_factor_and_replay_verifies(quiet_run):
    lockstep = _report(quiet_run.out)["lockstep"]
    assert lockstep["period_s"] == pytest.approx(0.02)
    assert lockstep["real_time_factor"] > 0
    assert lockstep["sim_span_s"] > DURATION_S
    assert lockstep["dropped_vehicles"] == []
    assert "real-time factor" in quiet_run.stdout
    replay_verifies(quiet_run.mcap)


# --- a dead and a hung agent ----------------------------------------------------------------


def _fleet(procs: Procs, tmp: Path, timeout_s: float) -> tuple[str, int]:
    fleet = new_fleet("lsf")
    base = free_port_base(8)
    ports = ["--agent-port-base", str(base), "--plant-port-base", str(base + 4)]
    procs.start("plant", [
        PY, "-m", "sitl_plant", "--scenario", str(SCENARIO), "--fleet", fleet, "--gcs-port", "0",
        "--lockstep", "--speed", "1", "--lockstep-timeout", str(timeout_s), "--status-interval-s", "0.5",
        *ports,
    ])
    wait_for(lambda: "PLANT_READY" in procs.log("plant"), 30, "the plant")
    for i in range(1, 5):
        procs.start(f"agent{i}", [PY, "-m", "agent_proc", "--fleet", fleet, "--id", str(i), "--lockstep", *ports])
    procs.start("ground", [
        PY, "-m", "ground_station", "run", str(SCENARIO), "--fleet", fleet, "--lockstep",
        "--duration", "30",
    ])
    wait_for(lambda: all("running" in procs.log(f"agent{i}") for i in range(1, 5)), 90, "4 agents running")
    return fleet, base


def test_killed_agent_leaves_the_barrier_and_its_neighbours_hold(tmp_path):
    with Procs(tmp_path) as procs:
        _fleet(procs, tmp_path, timeout_s=30.0)
        time.sleep(2.0)
        held_before = {i: procs.log(f"agent{i}").count("holding") for i in (1, 2, 4)}
        killed_at = time.monotonic()
        procs["agent3"].signal(signal.SIGKILL)
        wait_for(lambda: "vehicle 3 left the lockstep barrier" in procs.log("plant"), 15,
                 "the plant to see agent 3 gone")
        # Far sooner than the 30 s timeout: liveliness, not the timeout, took it out.
        assert time.monotonic() - killed_at < 15
        sim_then = plant_sim_s(procs)
        wait_for(lambda: plant_sim_s(procs) > sim_then + 2.0, 20, "sim time to go on without agent 3")
        # Its vehicle fails safe in sim time; its neighbours (1, 2, 4 all neighbour 3) hold.
        wait_for(lambda: "vehicle 3: offboard setpoints lost: HOLD" in procs.log("plant"), 20,
                 "vehicle 3 to fail safe")
        for i in (1, 2, 4):
            wait_for(lambda i=i: procs.log(f"agent{i}").count("holding") > held_before[i], 20,
                     f"agent {i} to hold")
        assert "dropped from the lockstep barrier" not in procs.log("plant")


def test_stopped_agent_leaves_by_its_lease_and_comes_back(tmp_path):
    """SIGSTOP freezes Zenoh too: the agent's liveliness lease (1 s) runs out long before the
    plant's wall timeout, so it leaves the barrier by name and the others go on; SIGCONT brings
    its setpoints for the current tick back, and with them the vehicle."""
    with Procs(tmp_path) as procs:
        _fleet(procs, tmp_path, timeout_s=30.0)
        time.sleep(2.0)
        procs["agent2"].signal(signal.SIGSTOP)
        stopped_at = time.monotonic()
        try:
            wait_for(lambda: "vehicle 2 left the lockstep barrier" in procs.log("plant"), 15,
                     "the plant to see agent 2 gone")
            assert time.monotonic() - stopped_at < 15
            sim_then = plant_sim_s(procs)
            wait_for(lambda: plant_sim_s(procs) > sim_then + 2.0, 20, "sim time to go on without agent 2")
        finally:
            procs["agent2"].signal(signal.SIGCONT)
        wait_for(lambda: "vehicle 2 rejoined the lockstep barrier" in procs.log("plant"), 30,
                 "vehicle 2 to rejoin")
        assert "dropped from the lockstep barrier" not in procs.log("plant")


def test_a_silent_vehicle_is_dropped_after_the_wall_timeout_and_named(tmp_path):
    """A peer that is alive but does not tick (here a bare MAVLink client with no liveliness
    token) is dropped after --lockstep-timeout of wall time, named in the log and the status
    line; time goes on for the others, and its tick for the current instant brings it back."""
    from sitl_plant.testing import MavClient
    from swarm.mavlink.commands import send_velocity_target
    from swarm.mavlink.conventions import LOCKSTEP_TICK_MASK, MAV_FRAME_LOCAL_NED

    base = free_port_base(4)
    with Procs(tmp_path) as procs:
        procs.start("plant", [
            PY, "-m", "sitl_plant", "--vehicles", "2", "--no-zenoh", "--gcs-port", "0", "--lockstep",
            "--lockstep-timeout", "2", "--status-interval-s", "0.5",
            "--agent-port-base", str(base), "--plant-port-base", str(base + 2),
        ])
        wait_for(lambda: "PLANT_READY" in procs.log("plant"), 30, "the plant")
        clients = [MavClient(base + i, i + 1) for i in range(2)]
        try:
            def now_ms(c: MavClient) -> int | None:
                c.pump(0.05)
                loc = c.latest.get("LOCAL_POSITION_NED")
                return None if loc is None else int(loc.time_boot_ms)

            def tick(c: MavClient, ms: int) -> None:
                send_velocity_target(c.conn.mav, c.target, 1, (0.0, 0.0, 0.0), frame=MAV_FRAME_LOCAL_NED,
                                     type_mask=LOCKSTEP_TICK_MASK, time_boot_ms=ms)

            for c in clients:
                wait_for(lambda c=c: now_ms(c) is not None, 10, f"telemetry of vehicle {c.target}")
                tick(c, 0)
            wait_for(lambda: "sim time starts" in procs.log("plant"), 10, "both vehicles to join")
            # Vehicle 1 ticks on, vehicle 2 is silent.
            deadline = time.monotonic() + 8
            silent_since = time.monotonic()
            while time.monotonic() < deadline and "vehicle 2 dropped" not in procs.log("plant"):
                ms = now_ms(clients[0])
                if ms is not None:
                    tick(clients[0], ms)
            waited = time.monotonic() - silent_since
            assert "vehicle 2 dropped from the lockstep barrier" in procs.log("plant")
            assert 1.5 <= waited <= 6, waited
            wait_for(lambda: re.search(r'"dropped": \[2\]', procs.log("plant")), 5, "vehicle 2 in the status")
            # Time goes on with vehicle 1 alone.
            start_ms = now_ms(clients[0]) or 0
            for _ in range(100):
                ms = now_ms(clients[0])
                if ms is not None:
                    tick(clients[0], ms)
            assert (now_ms(clients[0]) or 0) > start_ms
            # Vehicle 2's tick for the current instant brings it back.
            ms = now_ms(clients[1])
            while True:
                newer = now_ms(clients[1])
                if newer == ms:
                    break
                ms = newer
            tick(clients[1], ms)
            wait_for(lambda: "vehicle 2 rejoined" in procs.log("plant"), 5, "vehicle 2 to rejoin")
        finally:
            for c in clients:
                c.close()
