"""The fleet-wide pause (issue 16, first bullet) on real processes: real Zenoh, real MAVLink.

- Lockstep, a ground hold scheduled mid-mission (tests/pause_tool.py): every agent holds on the
  same tick, the mission clock stands (t_s, d(t) and the rotation), everyone resumes on the
  same tick where they stopped; the shape stays within 0.3 m of the best-fitting scale of the
  desired shape during the pause and the steady state after it is < 0.05 m (raw maximum); the
  report lists the pause; replay --verify recomputes every command.
- Lockstep, agent 2 frozen (SIGSTOP) and continued (SIGCONT) on sim time: every agent holds
  within one control period of the first (sim time), all on the same mission clock, and the
  fleet resumes and reconverges; the whole shape (vehicle 2's included) keeps within 0.3 m.
- Issue 16's acceptance, lockstep: `swarm run scenarios/paper_square_stop.toml --lockstep`
  ([[faults]] stop agent 2 at 12 s, cont at 13 s). Vehicle 2 flies its last setpoint until its
  failsafe (COM_OF_LOSS_T, 0.5 s); the fleet coasts with it, each on its last command, then
  holds: over [12, 16] s the shape error against the best-fitting scale of the desired shape
  stays < 0.3 m, after the resume the steady state is < 0.05 m and the rotation rate is the
  paper's (w / (1 + s(t)) on the mission clock) within 2%; the report lists the pause and replay
  --verify recomputes every command, the coasts included.
- Real time, the agent that triggered a pause dies: the fleet keeps holding for it (its
  neighbours do), and resumes once it is restarted: never wedged. Only what load cannot break.

Multi-process runs: slow, run them under the shared lock.
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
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

from swarm.formation import scaling
from swarm.messages import ControlReport, FleetCommand, PauseWish, TruthFrame, decode
from swarm.recording.mcap_io import iter_messages
from swarm.recording.rundata import load_design

pytestmark = pytest.mark.slow

SCENARIO = REPO / "scenarios" / "paper_square.toml"
NS = 1_000_000_000
PERIOD_NS = 20_000_000
HOLD_AT_S, RESUME_AT_S = 6.0, 7.0
LEAD_S = 0.01  # the paper square's hold lead at 50 Hz (half a period)


def _read(mcap: Path):
    t0 = None
    controls: dict[int, list[ControlReport]] = {}
    truth: list[TruthFrame] = []
    wishes: list[PauseWish] = []
    for topic, _log, _pub, data in iter_messages(mcap):
        if topic.endswith("/control"):
            r = decode(data, ControlReport)
            controls.setdefault(r.agent_id, []).append(r)
        elif topic.endswith("/plant/truth"):
            truth.append(decode(data, TruthFrame))
        elif topic.endswith("/pause"):
            wishes.append(decode(data, PauseWish))
        elif topic.endswith("/cmd"):
            c = decode(data, FleetCommand)
            if c.kind == "start" and t0 is None:
                t0 = c.t0_ns
    for reports in controls.values():
        reports.sort(key=lambda r: r.stamp_ns)
    truth.sort(key=lambda f: f.stamp_ns)
    assert t0 is not None
    return t0, controls, truth, wishes


def _shape_error_m(frame: TruthFrame, edges: list[tuple[int, int, float]]) -> float:
    """Max edge error against the best-fitting scale of the desired shape."""
    pos = {v.id: np.asarray(v.position, dtype=float) for v in frame.vehicles}
    lengths = np.array([np.linalg.norm(pos[a] - pos[b]) for a, b, _ in edges])
    d = np.array([d for _a, _b, d in edges])
    scale = float(lengths @ d / (d @ d))
    return float(np.max(np.abs(lengths - scale * d)))


def _design_edges(mcap: Path) -> list[tuple[int, int, float]]:
    design = load_design(mcap)
    assert design is not None
    return [(e.tail, e.head, e.distance) for e in design.edges]


def _angle(frame: TruthFrame, a: int = 1, b: int = 2) -> float:
    pos = {v.id: v.position for v in frame.vehicles}
    return math.atan2(pos[a][1] - pos[b][1], pos[a][0] - pos[b][0])


def _pause_window(controls: dict[int, list[ControlReport]], after_ns: int) -> tuple[dict[int, int], dict[int, int]]:
    """Per agent: the first fleet-pause/held tick after after_ns, and the first flying tick after it."""
    first, resumed = {}, {}
    for aid, reports in controls.items():
        held = next(r for r in reports if r.stamp_ns >= after_ns and r.holding)
        first[aid] = held.stamp_ns
        resumed[aid] = next(r.stamp_ns for r in reports if r.stamp_ns > held.stamp_ns and not r.holding)
    return first, resumed


# --- lockstep: a scheduled ground hold --------------------------------------------------------


def _held(out: Path) -> RunResult:
    fleet = new_fleet("ph")
    base = free_port_base(8)
    tool = subprocess.Popen(
        [PY, str(REPO / "tests" / "pause_tool.py"), "--fleet", fleet, "--hold-at", str(HOLD_AT_S),
         "--resume-at", str(RESUME_AT_S)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        time.sleep(1.5)  # its subscription up before the start command
        proc = subprocess.run(
            [PY, "-m", "swarm", "run", str(SCENARIO), "--lockstep", "--out", str(out), "--duration", "16",
             "--fleet", fleet, "--agent-port-base", str(base), "--plant-port-base", str(base + 4)],
            cwd=REPO, capture_output=True, text=True, timeout=600,
        )
        tool_out = tool.communicate(timeout=60)[0]
    finally:
        if tool.poll() is None:
            tool.kill()
            tool.wait()
    assert "PAUSE_TOOL_DONE" in tool_out, tool_out
    assert "hold acked by [1, 2, 3, 4]" in tool_out and "resume acked by [1, 2, 3, 4]" in tool_out, tool_out
    run = RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def held_run(tmp_path_factory) -> RunResult:
    return _held(tmp_path_factory.mktemp("pause") / "hold")


def test_the_same_ground_hold_run_twice_gives_the_same_commands(held_run, tmp_path):
    """Lockstep stays deterministic with a pause: the hold and the resume are on the schedule,
    every agent decides on the same messages, so every command is the same in both runs."""
    again = _held(tmp_path / "again")
    t0a, ca, _ta, _wa = _read(held_run.mcap)
    t0b, cb, _tb, _wb = _read(again.mcap)
    end = 15 * NS  # the mission window (the stop's tail varies by a few steps)
    first = {(a, r.stamp_ns - t0a): tuple(r.command_body_m_s) for a, rs in ca.items() for r in rs if r.stamp_ns - t0a <= end}
    second = {(a, r.stamp_ns - t0b): tuple(r.command_body_m_s) for a, rs in cb.items() for r in rs if r.stamp_ns - t0b <= end}
    assert len(first) > 2000 and first.keys() == second.keys()
    differ = [k for k in first if first[k] != second[k]]
    print(f"{len(first)} commands, {len(differ)} differ")
    assert not differ, differ[:5]


def test_a_ground_hold_pauses_every_agent_and_the_mission_clock(held_run):
    t0, controls, truth, _wishes = _read(held_run.mcap)
    design = load_design(held_run.mcap)
    d_star = {e.id: e.distance for e in design.edges}
    first, resumed = _pause_window(controls, t0 + int(HOLD_AT_S * NS))
    # Scheduled on the grid: every agent holds on the same tick, and resumes on the same tick.
    assert max(first.values()) - min(first.values()) <= PERIOD_NS, first
    assert len(set(resumed.values())) == 1, resumed
    hold_ns, resume_ns = min(first.values()), resumed[1]
    assert hold_ns - (t0 + int(HOLD_AT_S * NS)) <= 2 * PERIOD_NS
    # Resume: the last clear (the resume command's tick) + 5 periods.
    assert 0 < resume_ns - (t0 + int(RESUME_AT_S * NS)) <= 8 * PERIOD_NS, (resume_ns - t0) / NS
    frozen = {r.t_s for rs in controls.values() for r in rs if hold_ns <= r.stamp_ns < resume_ns}
    assert len(frozen) == 1, sorted(frozen)[:5]  # the clock stands, the same for all
    (frozen_s,) = frozen
    assert abs(frozen_s - (hold_ns - t0) / NS) < 1e-9
    for aid, reports in controls.items():
        during = [r for r in reports if hold_ns <= r.stamp_ns < resume_ns]
        assert all(r.holding for r in during), aid
        assert all(r.hold_reason.startswith(("commanded hold", "fleet pause")) for r in during), aid
        after = [r for r in reports if r.stamp_ns >= resume_ns]
        for r in after:  # the mission clock goes on from where it stood
            assert abs(r.t_s - (frozen_s + (r.stamp_ns - resume_ns) / NS)) < 1e-6, (aid, r.t_s)
            assert r.mission_t0_ns == t0 + (resume_ns - hold_ns)
        # d(t) = (1 + s(t)) d* on the mission clock (at the law's instant, half a period on):
        # it resumes where it stopped, not where the second of hold would have taken it.
        before = [r for r in reports if r.stamp_ns < hold_ns and r.edges][-1]
        for r in (before, after[0], after[len(after) // 2]):
            for e in r.edges:
                expected = float(scaling.scale_of_t(design.scaling, r.t_s + LEAD_S)) * d_star[e.edge]
                assert abs(e.desired_m - expected) < 1e-6, (aid, r.t_s, e.desired_m, expected)

    edges = _design_edges(held_run.mcap)
    in_pause = [f for f in truth if hold_ns <= f.stamp_ns <= resume_ns + NS]
    worst = max(_shape_error_m(f, edges) for f in in_pause)
    print(f"shape error (best-fit scale) during the pause: {worst:.4f} m")
    assert worst < 0.3
    # The rotation stands: once the vehicles have stopped (0.5 s), the formation does not turn.
    still = [f for f in truth if hold_ns + NS // 2 <= f.stamp_ns <= resume_ns]
    turned = abs(_angle(still[-1]) - _angle(still[0]))
    print(f"formation turned {turned:.5f} rad while paused")
    assert turned < 0.01


def test_the_report_lists_the_pause_and_judges_the_steady_state_on_the_mission_clock(held_run):
    rep = json.loads((held_run.out / "report.json").read_text())
    pauses = rep["pauses"]
    assert len(pauses) == 1, pauses
    (p,) = pauses
    assert p["cause"] == "ground hold" and p["agents"] == [1, 2, 3, 4]
    assert abs(p["start_s"] - HOLD_AT_S) <= 0.05 and 0 < p["end_s"] - RESUME_AT_S <= 0.2, p
    assert abs(p["mission_s"] - p["start_s"]) < 1e-9
    form = rep["formation"]
    print(f"steady state max |e| after the pause: {form['steady_state_max_abs_error_m']:.5f} m")
    assert form["steady_state_from_s"] > p["end_s"]
    assert form["steady_state_max_abs_error_m"] < 0.05  # raw maximum, nothing excluded
    text = subprocess.run([PY, "-m", "swarm", "report", str(held_run.mcap)], cwd=REPO,
                          capture_output=True, text=True, timeout=300).stdout
    print(text)
    assert "fleet pauses: 1" in text and "ground hold" in text
    w = form["angular_velocity_rad_s"]
    assert abs(w["measured"] - w["expected_mean"]) < 0.02 * abs(w["expected_mean"]), w


def test_replay_verifies_every_command_across_the_pause(held_run):
    replay_verifies(held_run.mcap)


# --- lockstep: agent 2 frozen ------------------------------------------------------------------


def _lockstep_fleet(procs: Procs, root: Path, duration_s: float) -> str:
    fleet = new_fleet("pls")
    base = free_port_base(8)
    ports = ["--agent-port-base", str(base), "--plant-port-base", str(base + 4)]
    procs.start("plant", [
        PY, "-m", "sitl_plant", "--scenario", str(SCENARIO), "--fleet", fleet, "--gcs-port", "0",
        "--lockstep", "--speed", "max", "--lockstep-timeout", "30", "--status-interval-s", "0.2", *ports,
    ])
    wait_for(lambda: "PLANT_READY" in procs.log("plant"), 30, "the plant")
    procs.start("recorder", [PY, "-m", "swarm", "record", "--lockstep", "--fleet", fleet,
                             "--out", str(root / "run.mcap"), "--scenario", str(SCENARIO)])
    time.sleep(1.0)
    for i in range(1, 5):
        procs.start(f"agent{i}", [PY, "-m", "agent_proc", "--fleet", fleet, "--id", str(i), "--lockstep", *ports])
    procs.start("ground", [PY, "-m", "ground_station", "run", str(SCENARIO), "--fleet", fleet, "--lockstep",
                           "--duration", str(duration_s)])
    wait_for(lambda: all("running" in procs.log(f"agent{i}") for i in range(1, 5)), 120, "4 agents running")
    return fleet


@pytest.mark.lockstep
def test_a_frozen_agent_pauses_the_whole_fleet_on_one_clock_in_lockstep(tmp_path):
    """At --speed max agent 2 spends more of its wall time in its ticks, so the SIGSTOP lands
    mid-tick more often (the freeze that left it one period off: swarm.formation.pause._stand)."""
    with Procs(tmp_path) as procs:
        _lockstep_fleet(procs, tmp_path, duration_s=24.0)
        start_sim = plant_sim_s(procs)
        wait_for(lambda: plant_sim_s(procs) >= start_sim + 4.0, 60, "4 s of mission")
        procs["agent2"].signal(signal.SIGSTOP)
        try:
            wait_for(lambda: "vehicle 2 left the lockstep barrier" in procs.log("plant"), 20,
                     "the plant to see agent 2 gone")
            left = plant_sim_s(procs)
            wait_for(lambda: plant_sim_s(procs) >= left + 1.0, 30, "1 s of sim time without agent 2")
        finally:
            procs["agent2"].signal(signal.SIGCONT)
        wait_for(lambda: procs["ground"].poll() is not None, 240,
                 "the ground station to end the mission")
        procs["recorder"].signal(signal.SIGINT)
        wait_for(lambda: procs["recorder"].poll() is not None, 30, "the recorder to close")
        logs = {i: procs.log(f"agent{i}") for i in range(1, 5)}
    t0, controls, truth, wishes = _read(tmp_path / "run.mcap")
    # Every agent held for the fleet pause, within one period of the first (sim time).
    stop_ns = None
    for r in sorted((r for rs in controls.values() for r in rs), key=lambda r: r.stamp_ns):
        if r.holding and r.stamp_ns > t0 + 2 * NS:
            stop_ns = r.stamp_ns
            break
    assert stop_ns is not None
    first = {}
    for aid in (1, 3, 4):
        first[aid] = next(r.stamp_ns for r in controls[aid] if r.stamp_ns >= stop_ns and r.holding)
    print("first holds (ms after the first):", {a: (ns - stop_ns) / 1e6 for a, ns in first.items()})
    assert max(first.values()) - stop_ns <= PERIOD_NS + PERIOD_NS  # one period + (sim) latency
    # The mission clock: the same frozen time for everyone, one resume instant, one clock after
    # (agent 2's first ticks after SIGCONT are at its old instant, before it knows: not counted).
    resume = {}
    for aid in (1, 3, 4):
        back = next((r for r in controls[aid] if r.stamp_ns > first[aid] and not r.holding), None)
        assert back is not None, f"agent {aid} never resumed: {logs[aid][-1500:]}"
        resume[aid] = back
    assert len({r.stamp_ns for r in resume.values()}) == 1, {a: r.stamp_ns for a, r in resume.items()}
    epochs = {r.mission_t0_ns for r in resume.values()}
    assert len(epochs) == 1, epochs
    (epoch,) = epochs
    resumed_ns = resume[1].stamp_ns
    later = [r for rs in controls.values() for r in rs if r.stamp_ns >= resumed_ns]
    assert {r.mission_t0_ns for r in later} == {epoch}
    assert any(r.agent_id == 2 and not r.holding for r in later), "agent 2 never flew again"
    # Where each agent's mission clock stood from its first hold: the fleet's standing time (with
    # the coast, its end), agreed down to the lowest any paused agent holds (swarm.formation.pause).
    # Agent 2, frozen a tick behind the others, brings it down by that tick once it is back
    # (S13, S16: 4.64 s, then 4.62 s for all): one standing time at the resume, moved at most a period.
    stood = {aid: [r.t_s for r in controls[aid] if first[aid] <= r.stamp_ns < resumed_ns] for aid in (1, 3, 4)}
    at_resume = {aid: ts[-1] for aid, ts in stood.items()}
    assert len(set(at_resume.values())) == 1, at_resume
    values = {t for ts in stood.values() for t in ts}
    assert max(values) - min(values) <= PERIOD_NS / NS + 1e-9, sorted(values)
    print(f"paused at mission t = {min(values):.3f} s for {(resumed_ns - stop_ns) / NS:.2f} s (sim),"
          f" standing times {sorted(values)}")
    edges = _design_edges(tmp_path / "run.mcap")
    resume_ns = resumed_ns
    during = [f for f in truth if stop_ns <= f.stamp_ns <= resume_ns]
    worst = max(_shape_error_m(f, edges) for f in during)
    # Vehicle 2 flies its last setpoint for COM_OF_LOSS_T (0.5 s of sim time) once its agent has
    # left the barrier, while the others hold at once: the whole shape bends by that drift
    # (printed). The vehicles the fleet controls keep their shape.
    others = [(a, b, d) for a, b, d in edges if 2 not in (a, b)]
    kept = max(_shape_error_m(f, others) for f in during)
    print(f"shape error (best-fit scale) during the pause: {worst:.4f} m (all), {kept:.4f} m (1, 3, 4)")
    assert kept < 0.3
    # The fleet coasts with vehicle 2 until its failsafe (agent_proc.pause_sync): the whole shape
    # keeps too (it bent 1.4 m when the others stopped at once).
    assert worst < 0.3
    late = [f for f in truth if f.stamp_ns >= resume_ns + 5 * NS and f.t is not None]
    assert late, "no mission left after the resume"
    rep = json.loads(subprocess.run(
        [PY, "-m", "swarm", "report", str(tmp_path / "run.mcap"), "--json"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    ).stdout)
    print("pauses:", rep["pauses"])
    assert rep["pauses"] and any("2" in p["cause"] for p in rep["pauses"])
    # Steady state after the resume on the fleet's mission clock (raw maximum).
    assert rep["formation"]["steady_state_from_s"] > (resume_ns - t0) / NS
    print(f"steady state max |e|: {rep['formation']['steady_state_max_abs_error_m']:.5f} m")
    assert rep["formation"]["steady_state_max_abs_error_m"] < 0.05
    assert all(w.t0_ns == t0 for w in wishes)


# --- issue 16's acceptance: [[faults]] stop agent 2 at 12 s, cont at 13 s (lockstep) ---------------


STOP_SCENARIO = REPO / "scenarios" / "paper_square_stop.toml"


@pytest.fixture(scope="module")
def stop_run(tmp_path_factory) -> RunResult:
    out = tmp_path_factory.mktemp("pause") / "stop"
    fleet = new_fleet("pst")
    base = free_port_base(8)
    proc = subprocess.run(
        [PY, "-m", "swarm", "run", str(STOP_SCENARIO), "--lockstep", "--out", str(out), "--fleet", fleet,
         "--agent-port-base", str(base), "--plant-port-base", str(base + 4)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    run = RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return run


def acceptance_numbers(mcap: Path, rep: dict, window_s=(12.0, 16.0), after_s: float = 16.0,
                       end_s: float = 19.9) -> dict:
    """Issue 16's first acceptance from the plant's truth: the shape error against the best-fitting
    scale over window_s, and over [after_s, end_s] the max edge error against d(t) = (1 + s(t)) d*
    and the rotation rate against the paper's w / (1 + s(t)), both on the fleet's mission clock."""
    from swarm.recording.pause_report import mission_time

    design = load_design(mcap)
    edges = [(e.tail, e.head, e.distance) for e in design.edges]
    _t0, _controls, truth, _wishes = _read(mcap)
    frames = [f for f in truth if f.t is not None]
    shape = max(_shape_error_m(f, edges) for f in frames if window_s[0] <= f.t <= window_s[1])
    late = [f for f in frames if after_s <= f.t <= end_s]
    t = np.array([f.t for f in late])
    m = mission_time(t, rep["pauses"])
    d = np.array([dd for _a, _b, dd in edges])
    worst = 0.0
    for f, mm in zip(late, m, strict=True):
        pos = {v.id: np.asarray(v.position, dtype=float) for v in f.vehicles}
        lengths = np.array([np.linalg.norm(pos[a] - pos[b]) for a, b, _ in edges])
        worst = max(worst, float(np.max(np.abs(lengths - float(scaling.scale_of_t(design.scaling, mm)) * d))))
    angle = np.unwrap([_angle(f) for f in late])
    measured = (angle[-1] - angle[0]) / (t[-1] - t[0])
    w = float(design.angular_velocity)
    rate = w / np.array([float(scaling.scale_of_t(design.scaling, mm)) for mm in m])
    expected = float(np.sum((rate[1:] + rate[:-1]) / 2 * np.diff(m)) / (t[-1] - t[0]))
    return {"shape_m": shape, "steady_m": worst, "rate_measured": float(measured), "rate_expected": expected,
            "rate_error": abs(abs(measured) - abs(expected)) / abs(expected)}


@pytest.mark.lockstep
def test_a_stopped_agent_bends_the_shape_less_than_0_3_m_and_the_fleet_comes_back_on_the_papers_motion(stop_run):
    rep = json.loads((stop_run.out / "report.json").read_text())
    (p,) = rep["pauses"]
    # The stop gate is at 12 s: agent 2's neighbours hold on the next tick, for it; the pause
    # coasts until vehicle 2's failsafe (its last state at 12 s + COM_OF_LOSS_T 0.5 s).
    assert p["start_s"] == pytest.approx(12.02) and p["agent"] in (1, 3) and "neighbours [2]" in p["cause"], p
    assert p["coast_until_s"] == pytest.approx(12.5) and p["mission_s"] == pytest.approx(12.5), p
    assert p["end_s"] is not None and p["end_s"] < 16.0, p
    t0, controls, _truth, _wishes = _read(stop_run.mcap)
    first, resumed = _pause_window(controls, t0 + 12 * NS)
    held = [ns for a, ns in first.items() if a != 2]  # 2 holds only once it is back
    assert max(held) - min(held) <= PERIOD_NS, first  # 4 one tick after its neighbours
    assert len(set(resumed.values())) == 1, resumed  # all four on one tick
    later = {r.mission_t0_ns for rs in controls.values() for r in rs if r.stamp_ns >= resumed[1]}
    assert len(later) == 1, later  # one mission clock
    coasts = {a: [r for r in rs if r.coast_body_m_s is not None] for a, rs in controls.items() if a != 2}
    assert all(coasts.values()), {a: len(c) for a, c in coasts.items()}
    assert all(max(r.stamp_ns for r in c) == t0 + int(12.5 * NS) for c in coasts.values())
    n = acceptance_numbers(stop_run.mcap, rep)
    print(f"acceptance (lockstep): shape error over [12, 16] s {n['shape_m']:.4f} m, steady state after the"
          f" resume {n['steady_m']:.5f} m, rotation {n['rate_measured']:.5f} rad/s for {n['rate_expected']:.5f}"
          f" ({100 * n['rate_error']:.2f} %)")
    assert n["shape_m"] < 0.3
    assert n["steady_m"] < 0.05
    assert n["rate_error"] < 0.02


@pytest.mark.lockstep
def test_replay_verifies_every_command_of_the_stop_run_the_coasts_included(stop_run):
    """Every recorded command is recomputed, each coast checked to be its agent's last command of
    the law. A tick may name agent 2's last state that never reached the recorder (in flight
    when the launcher stopped it: its neighbour had it, the recorder's link went with the
    lease): that tick cannot be re-simulated, and nothing else may be missing."""
    from swarm.recording.replay import verify

    t0, _controls, _truth, _wishes = _read(stop_run.mcap)
    result = verify(stop_run.mcap)
    for _aid, verdict in sorted(result.agents.items()):
        print(verdict.text(result.tolerance))
        assert verdict.ticks > 800 and verdict.mismatches == 0, verdict.first_mismatch
        for what in verdict.missing:
            found = re.search(r"state seq \d+ of agent 2 \(stamp (\d+)\) is not recorded", what)
            assert found and 12 * NS <= int(found[1]) - t0 <= 12 * NS + PERIOD_NS, what


def test_real_time_stop_keeps_the_shape_and_comes_back_on_one_clock(tmp_path):
    """The same acceptance scenario in real time: agent 2 SIGSTOPped at 12 s of wall mission time.
    Its neighbours see its state stale after neighbour_timeout_s (0.5 s, flying the law on its
    extrapolated state meanwhile, which is what its vehicle does), when its failsafe comes too.
    Only load-proof bounds are asserted (a stall of the machine in the window bends anything);
    the acceptance numbers are printed."""
    fleet = new_fleet("prs")
    base = free_port_base(8)
    out = tmp_path / "rt"
    proc = subprocess.run(
        [PY, "-m", "swarm", "run", str(STOP_SCENARIO), "--out", str(out), "--fleet", fleet, "--converge-tol", "0.25",
         "--agent-port-base", str(base), "--plant-port-base", str(base + 4)],
        cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["pauses"] and any("neighbours [2]" in p["cause"] for p in rep["pauses"]), rep["pauses"]
    assert all(p["end_s"] is not None and p["end_s"] < 18.0 for p in rep["pauses"]), rep["pauses"]
    _t0, controls, _truth, _wishes = _read(out / "run.mcap")
    assert len({rs[-1].mission_t0_ns for rs in controls.values()}) == 1  # one mission clock at the end
    n = acceptance_numbers(out / "run.mcap", rep, after_s=max(p["end_s"] for p in rep["pauses"]) + 1.0)
    print(f"acceptance (real time): shape error over [12, 16] s {n['shape_m']:.4f} m, steady state after the"
          f" resume {n['steady_m']:.5f} m, rotation {n['rate_measured']:.5f} rad/s for {n['rate_expected']:.5f}"
          f" ({100 * n['rate_error']:.2f} %); pauses {rep['pauses']}")
    assert n["shape_m"] < 1.0
    assert n["steady_m"] < 0.5 and n["rate_error"] < 0.1


# --- real time: the agent that triggered the pause dies --------------------------------------


def _realtime_fleet(procs: Procs, duration_s: float) -> tuple[str, list[str]]:
    fleet = new_fleet("prt")
    base = free_port_base(8)
    ports = ["--agent-port-base", str(base), "--plant-port-base", str(base + 4)]
    procs.start("plant", [PY, "-m", "sitl_plant", "--scenario", str(SCENARIO), "--fleet", fleet,
                          "--gcs-port", "0", *ports])
    wait_for(lambda: "PLANT_READY" in procs.log("plant"), 30, "the plant")
    for i in range(1, 5):
        procs.start(f"agent{i}", [PY, "-m", "agent_proc", "--fleet", fleet, "--id", str(i), *ports])
    procs.start("ground", [PY, "-m", "ground_station", "run", str(SCENARIO), "--fleet", fleet,
                           "--duration", str(duration_s)])
    wait_for(lambda: all("running" in procs.log(f"agent{i}") for i in range(1, 5)), 120, "4 agents running")
    return fleet, ports


def _ground(fleet: str, kind: str) -> None:
    proc = subprocess.run([PY, "-m", "ground_station", kind, "--fleet", fleet], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode in (0, 5, 6), proc.stdout[-1500:] + proc.stderr[-1500:]


def test_the_pause_survives_the_agent_that_triggered_it_dying(tmp_path):
    """Agent 1 wishes the pause (a ground hold), dies while the fleet holds, and the ground
    resumes: its wish is forgotten with its liveliness, but its neighbours now hold for it
    (lost), so the fleet stays paused; restarted, it takes the fleet's clock and everyone flies."""
    with Procs(tmp_path) as procs:
        fleet, ports = _realtime_fleet(procs, duration_s=120.0)
        time.sleep(3.0)
        _ground(fleet, "hold")
        wait_for(lambda: all("fleet pause" in procs.log(f"agent{i}") for i in (2, 3, 4)), 30,
                 "the fleet to pause")
        procs["agent1"].signal(signal.SIGKILL)
        wait_for(lambda: procs["agent1"].poll() is not None, 10, "agent 1 to die")
        time.sleep(2.0)
        _ground(fleet, "resume")
        mark = {i: len(procs.log(f"agent{i}")) for i in (2, 3, 4)}
        time.sleep(4.0)
        # Still paused: the neighbours of the dead agent hold for it (none "fleet resumed").
        for i in (2, 3, 4):
            assert "fleet resumed" not in procs.log(f"agent{i}")[mark[i]:], procs.log(f"agent{i}")[-1500:]
        procs.start("agent1b", [PY, "-m", "agent_proc", "--fleet", fleet, "--id", "1", *ports])
        wait_for(lambda: all("fleet resumed" in procs.log(f"agent{i}")[mark[i]:] for i in (2, 3, 4)), 90,
                 "the fleet to resume once agent 1 is back")
        wait_for(lambda: "running" in procs.log("agent1b"), 90, "the restarted agent 1 to run")
