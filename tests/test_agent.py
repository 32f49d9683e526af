"""Agent processes in real runs: the SITL plant + 4 `swarm-agent` processes + a ground side.

The accuracy of the law is judged on lockstep runs (`swarm run --lockstep`: simulated time, which
a busy or frozen machine cannot bend), on the raw maxima:
  - `paper_lockstep_run` (conftest) and `turned_lockstep`, the same square with every vehicle
    on another heading: the paper's motion, and the same motion in the world for any heading.
Two module-scoped real-time runs share their costs between the assertions that no load can
break (refusals, counted garbage, lifecycle, holds, rejoin; generous bounds):
  - `paper`: refusals and malformed inputs before the upload, a mission, then the fleet
    commands (hold, resume, stop, land) and a SIGTERM;
  - `turned`: other headings, a short mission, then agent 3 is SIGKILLed (all others
    neighbour it), restarted and rejoins with the same t0.
Formation numbers come from the plant's truth (never seen by the agents).
"""

from __future__ import annotations

import math
import re
import signal
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import pytest
from harness import (
    FleetHarness,
    FormationMetrics,
    design_angular_velocity,
    edge_list,
    formation_metrics,
    max_edge_errors,
    plan_configs,
)
from support import (
    LOCKSTEP_RUN_S,
    PY,
    REPO,
    Procs,
    RunResult,
    free_port_base,
    lockstep_swarm_run,
    new_fleet,
    wait_for,
)

from swarm.formation import control, scaling
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    ConfigEdge,
    ControlReport,
    FleetCommand,
    MuComponents,
    TruthFrame,
    decode,
    encode,
)
from swarm.net import keys, transport
from swarm.recording.mcap_io import iter_messages

SCENARIO = REPO / "scenarios" / "paper_square.toml"
RUN_S = 12.0  # the real-time `paper` mission
WINDOW = (RUN_S / 2, RUN_S)
TURNED_RUN_S = 6.0  # the real-time `turned` mission before the kill
LOCKSTEP_WINDOW = (LOCKSTEP_RUN_S / 2, LOCKSTEP_RUN_S)
TURNED_HEADINGS_DEG = [170.0, -100.0, 35.0, -15.0]
# The reconvergence after the restart, in real time: max |e| under this for RECONVERGED_HOLD_S.
# Generous, so that the machine's freezes (up to ~0.09 m on the breathing square) cannot break it.
RECONVERGED_M = 0.2
RECONVERGED_HOLD_S = 2.0

pytestmark = pytest.mark.slow


def expected_angular_velocity(w: float, cfg: AgentConfig, t_s: np.ndarray) -> float:
    """Mean turn rate over [t_s[0], t_s[-1]]: w, or the mean of w / (1 + s(t)) when the
    rotation is not scale-compensated (docs/paper-notes.md item 7; the paper's scenario is not)."""
    if cfg.scale_compensated_rotation:
        return w
    t = np.linspace(t_s[0], t_s[-1], 20001)
    return float(np.mean(w / scaling.scale_of_t(cfg.scaling, t)))


@dataclass
class Run:
    harness: FleetHarness
    t0_ns: int
    reports: list[ControlReport]
    states: list[AgentState]
    statuses: list[AgentStatus]
    notes: dict = field(default_factory=dict)


@dataclass
class Lockstep:
    """A finished lockstep `swarm run`, read back from its MCAP."""

    run: RunResult
    t0_ns: int
    frames: list[TruthFrame]
    configs: dict[int, AgentConfig]
    metrics: FormationMetrics  # over LOCKSTEP_WINDOW, every frame (no stall exclusion)


def _lockstep(run: RunResult, scenario: Path) -> Lockstep:
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    t0, frames = None, []
    for topic, _log, _pub, data in iter_messages(run.mcap):
        if topic.endswith("/plant/truth"):
            frames.append(decode(data, TruthFrame))
        elif t0 is None and topic.endswith("/cmd"):
            cmd = decode(data, FleetCommand)
            if cmd.kind == "start":
                t0 = cmd.t0_ns
    assert t0 is not None, f"{run.mcap}: no start command"
    configs = plan_configs(scenario, run.fleet)
    spec = next(iter(configs.values())).scaling
    metrics = formation_metrics(frames, edge_list(configs), spec, t0, LOCKSTEP_WINDOW)
    return Lockstep(run, t0, frames, configs, metrics)


@pytest.fixture(scope="module")
def paper_lockstep(paper_lockstep_run) -> Lockstep:
    return _lockstep(paper_lockstep_run, SCENARIO)


@pytest.fixture(scope="module")
def turned_lockstep(tmp_path_factory) -> Lockstep:
    """The paper's square with every vehicle on another heading, in lockstep."""
    tmp = tmp_path_factory.mktemp("turned_lockstep")
    scenario = _turned_scenario(tmp)
    return _lockstep(lockstep_swarm_run(scenario, tmp / "run", LOCKSTEP_RUN_S, "lturn"), scenario)


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    if not SCENARIO.exists():
        pytest.skip(f"{SCENARIO} is not there yet")
    procs = Procs(tmp_path_factory.mktemp("paper"))
    notes: dict = {}
    try:
        with FleetHarness(procs, scenario=SCENARIO) as h:
            h.start_plant()
            h.start_agents()
            h.wait_state("waiting_config")
            s, fleet = h.session, h.fleet
            # Before any configuration: commands that need one are refused with the reason.
            notes["early_start"] = h.command("start", ids=[1], t0_ns=time.time_ns())[1]
            # Uploads that must be refused.
            notes["garbage_ack"] = transport.request_config_bytes(s, fleet, 1, b"{not json")
            notes["foreign_ack"] = transport.request_config_bytes(s, fleet, 1, encode(h.configs[2]))
            extra = ConfigEdge(edge=2, tail=2, head=3, d_star_m=15.0, mu=MuComponents())
            bad = msgspec.structs.replace(h.configs[1], edges=[*h.configs[1].edges, extra])
            notes["non_incident_ack"] = transport.upload_config(s, fleet, bad)
            active = transport.Inbox(s, keys.agent_config_active(fleet, 1), AgentConfig, transport.DropCounter())
            h.upload()
            h.wait_state("configured")
            wait_for(lambda: active.drain() or None, 5, "the accepted configuration on config/active")
            h.takeoff()
            # Malformed payloads on keys the agents subscribe to (their neighbour subscriptions
            # exist since the upload; takeoff gave them time to reach this process): counted
            # and dropped, never fatal.
            raw = s.declare_publisher(keys.agent_state(fleet, 2))
            cmd_raw = s.declare_publisher(keys.fleet_cmd(fleet))
            for junk in (b"\x00\xff", b'{"v": 1, "agent_id": 2}', b"[]"):
                raw.put(junk)
                cmd_raw.put(junk)
            raw.undeclare()
            cmd_raw.undeclare()
            t0 = h.start()
            h.wait_mission_time(RUN_S + 0.2)
            reports = h.controls()
            states = h.states()
            # Commands after the measured window.
            notes["takeoff_running"] = h.command("takeoff", ids=[2])[2]
            notes["hold"] = h.command("hold")
            h.wait_state("holding")
            hold_ns = time.time_ns()
            time.sleep(0.3)
            notes["hold_window_ns"] = (hold_ns, time.time_ns())
            notes["resume"] = h.command("resume")
            h.wait_state("running")
            notes["stop"] = h.command("stop", ids=[4])
            h.wait_state("stopped", ids=[4])
            notes["land"] = h.command("land", ids=[4])
            h.wait_state("landing", "landed", ids=[4])
            notes["resume_stopped"] = h.command("resume", ids=[4])[4]
            proc = h.agents[1]
            proc.signal(signal.SIGTERM)
            notes["sigterm_code"] = proc.wait(15)
            notes["agent1_log"] = procs.log("agent1")
            yield Run(h, t0, reports, states, h.status_log(), notes)
    finally:
        procs.close()


def _turned_scenario(tmp: Path) -> Path:
    text = SCENARIO.read_text()
    line = "headings_deg = [" + ", ".join(f"{h:g}" for h in TURNED_HEADINGS_DEG) + "]"
    if re.search(r"(?m)^\s*headings_deg\s*=.*$", text):
        text = re.sub(r"(?m)^\s*headings_deg\s*=.*$", line, text)
    elif re.search(r"(?m)^\[initial\]\s*$", text):
        text = re.sub(r"(?m)^\[initial\]\s*$", "[initial]\n" + line, text)
    else:
        text += "\n[initial]\n" + line + "\n"
    path = tmp / "paper_square_turned.toml"
    path.write_text(text)
    with open(path, "rb") as f:
        assert tomllib.load(f)["initial"]["headings_deg"] == TURNED_HEADINGS_DEG
    return path


@pytest.fixture(scope="module")
def turned(tmp_path_factory):
    if not SCENARIO.exists():
        pytest.skip(f"{SCENARIO} is not there yet")
    tmp = tmp_path_factory.mktemp("turned")
    procs = Procs(tmp)
    notes: dict = {}
    try:
        with FleetHarness(procs, scenario=_turned_scenario(tmp)) as h:
            h.start_plant()
            h.start_agents()
            h.wait_state("waiting_config")
            h.upload()
            h.takeoff()
            t0 = h.start()
            h.wait_mission_time(TURNED_RUN_S)
            # Kill agent 3: agents 1, 2 and 4 all neighbour it.
            notes["kill_ns"] = h.kill(3)
            time.sleep(1.5)
            notes["restart_ns"] = time.time_ns()
            h.restart(3)
            h.wait_state("waiting_config", ids=[3])
            h.upload(ids=[3])
            acks = h.command("start", ids=[3], t0_ns=t0)
            assert acks[3].ok, acks[3].reason
            notes["rejoin_ns"] = time.time_ns()
            h.wait_state("running", ids=[3], timeout_s=30)
            notes["running_ns"] = time.time_ns()
            spec, edges = h.scaling(), h.edges()

            def reconverged() -> float | None:
                """Mission time since which max |e| < RECONVERGED_M, once that has held for
                RECONVERGED_HOLD_S."""
                t, err = max_edge_errors(h.truth(), edges, spec, t0, reports=h.controls())
                keep = t >= (notes["running_ns"] - t0) / 1e9
                t, err = t[keep], err[keep]
                bad = np.flatnonzero(err >= RECONVERGED_M)
                first_good = int(bad[-1]) + 1 if bad.size else 0
                if first_good >= t.size or t[-1] - t[first_good] < RECONVERGED_HOLD_S:
                    return None
                return float(t[first_good])

            notes["reconverged_t_s"] = wait_for(reconverged, 20, "the formation to reconverge")
            yield Run(h, t0, h.controls(), h.states(), h.status_log(), notes)
    finally:
        procs.close()


# --- the paper's motion -----------------------------------------------------------------------


@pytest.mark.lockstep
def test_paper_square_converges_to_the_papers_motion(paper_lockstep):
    """Judged in lockstep on the raw maximum (every frame of the window)."""
    m = paper_lockstep.metrics
    print(
        f"paper square (lockstep): steady-state max |e| {m.raw_steady_state_max_abs_error_m:.5f} m,"
        f" angular velocity {m.angular_velocity_rad_s:.5f} rad/s, side {m.side_m.min():.3f}..{m.side_m.max():.3f} m"
    )
    assert m.raw_steady_state_max_abs_error_m < 0.05
    w = design_angular_velocity(SCENARIO)
    assert w == pytest.approx(1 / 7.5, rel=1e-6)
    want = expected_angular_velocity(w, paper_lockstep.configs[1], m.t_s)
    print(f"angular velocity: design {w:.5f}, expected mean over the window {want:.5f} rad/s")
    assert abs(m.angular_velocity_rad_s - want) <= 0.02 * abs(want)
    # The square breathes between 11 and 19 m (15 m +- 2 h with h = 2).
    assert 10.8 < m.side_m.min() < 11.3 and 18.7 < m.side_m.max() < 19.2


def test_control_reports_carry_inputs_and_timing_and_replay_exactly(paper):
    reports = [r for r in paper.reports if r.t_s is not None and WINDOW[0] <= r.t_s <= WINDOW[1]]
    by_agent = {i: [r for r in reports if r.agent_id == i] for i in paper.harness.ids}
    assert all(len(rs) > 0.8 * 50 * (WINDOW[1] - WINDOW[0]) for rs in by_agent.values())
    assert not any(r.holding for r in reports)
    for r in reports:
        assert r.own_state.agent_id == r.agent_id and r.stamp_ns >= r.own_state.stamp_ns - 5_000_000
        assert sorted(n.agent_id for n in r.neighbours) == sorted(control.neighbours_of(paper.harness.configs[r.agent_id]))
        assert r.timing.compute_s >= 0 and r.timing.data_age_s >= 0 and r.config_id == paper.harness.configs[r.agent_id].config_id
        assert np.linalg.norm(r.command_body_m_s[:2]) <= paper.harness.configs[r.agent_id].max_speed_m_s + 1e-9
    # Replay: the recorded inputs reproduce every command bit for bit.
    states = {(s.agent_id, s.seq, s.stamp_ns): s for s in paper.states}
    checked = 0
    for r in reports[::7]:
        refs = [r.own_state, *r.neighbours]
        if not all((x.agent_id, x.seq, x.stamp_ns) in states for x in refs):
            continue  # a state the harness missed (best effort): skip this tick
        again = control.replay_command(
            paper.harness.configs[r.agent_id], r,
            lambda ref: states.get((ref.agent_id, ref.seq, ref.stamp_ns)), paper.t0_ns,
        )
        assert list(again.command_body_m_s) == r.command_body_m_s
        checked += 1
    assert checked > 100


def test_refusals_are_acked_with_the_reason(paper):
    n = paper.notes
    assert not n["early_start"].ok and "no configuration" in n["early_start"].reason
    assert not n["garbage_ack"].ok and "AgentConfig" in n["garbage_ack"].reason
    assert not n["foreign_ack"].ok and n["foreign_ack"].reason == "configuration for agent 2 sent to agent 1"
    assert not n["non_incident_ack"].ok
    assert n["non_incident_ack"].reason == "edge 2 (2->3) is not incident to agent 1"
    assert not n["takeoff_running"].ok and "already flying" in n["takeoff_running"].reason
    assert not n["resume_stopped"].ok and "not running" in n["resume_stopped"].reason


def test_malformed_payloads_are_counted_and_dropped(paper):
    last = {}
    for st in paper.statuses:
        last[st.agent_id] = st
    # Agents 1 and 3 neighbour agent 2: its garbage states are theirs to count.
    for i in (1, 3):
        assert last[i].dropped.get("AgentState", 0) >= 3, last[i].dropped
    for i in paper.harness.ids:
        assert last[i].dropped.get("FleetCommand", 0) >= 3, (i, last[i].dropped)
    assert last[1].dropped.get("AgentConfig", 0) >= 1


def test_lifecycle_transitions_and_commands(paper):
    seen = {}
    for st in paper.statuses:
        seen.setdefault(st.agent_id, [])
        if not seen[st.agent_id] or seen[st.agent_id][-1] != st.state:
            seen[st.agent_id].append(st.state)
    order = ["waiting_config", "configured", "arming", "taking_off", "ready", "running", "holding", "running"]
    for i, states in seen.items():
        it = iter(states)
        assert all(s in it for s in order), (i, states)
    assert "stopped" in seen[4] and seen[4].index("landing") > seen[4].index("stopped")
    hold_from, hold_to = paper.notes["hold_window_ns"]
    held = [r for r in paper.harness.controls() if hold_from <= r.stamp_ns <= hold_to]
    assert held and all(r.holding and r.hold_reason == control.COMMANDED_HOLD for r in held)
    assert all(r.command_body_m_s[:2] == [0.0, 0.0] for r in held)
    assert all(a.ok for a in paper.notes["hold"].values()) and all(a.ok for a in paper.notes["resume"].values())
    assert paper.notes["sigterm_code"] == 0, paper.notes["agent1_log"][-2000:]
    assert "SIGTERM: stopping" in paper.notes["agent1_log"]


# --- headings, and a neighbour killed and restarted -------------------------------------------


@pytest.mark.lockstep
def test_initial_headings_do_not_change_the_formation_motion(paper_lockstep, turned_lockstep):
    """Lockstep runs of the same square, one with every vehicle on another heading: the law works
    in relative positions rotated into each body frame, so the world motion must not change
    beyond what MAVLink's float32 fields and the heading's own float rounding leave."""
    a, b = paper_lockstep.metrics, turned_lockstep.metrics
    print(f"other headings (lockstep): steady-state max |e| {b.raw_steady_state_max_abs_error_m:.5f} m")
    assert b.raw_steady_state_max_abs_error_m < 0.05
    assert abs(b.angular_velocity_rad_s - a.angular_velocity_rad_s) <= 1e-4 * abs(a.angular_velocity_rad_s)
    t = np.linspace(*LOCKSTEP_WINDOW, 200)
    side_gap = float(np.max(np.abs(np.interp(t, a.t_s, a.side_m) - np.interp(t, b.t_s, b.side_m))))
    centroid_gap = max(
        np.max(np.abs(np.interp(t, a.t_s, a.centroid_ne_m[:, k]) - np.interp(t, b.t_s, b.centroid_ne_m[:, k])))
        for k in (0, 1)
    )
    dh = np.interp(t, a.t_s, a.heading_rad) - np.interp(t, b.t_s, b.heading_rad)
    heading_gap = float(np.max(np.abs(np.angle(np.exp(1j * dh)))))
    print(
        f"runs differ by at most {side_gap:.2e} m (side), {centroid_gap:.2e} m (centroid) and"
        f" {heading_gap:.2e} rad (heading)"
    )
    # A heading leaking into the law would differ by metres; the runs agree below 1e-5 here.
    assert side_gap < 1e-3 and centroid_gap < 1e-3 and heading_gap < 1e-4
    # The vehicles really did fly with other headings (yaw rate 0 kept them).
    yaws = {v.id: v.yaw for v in turned_lockstep.frames[-1].vehicles}
    for i, deg in enumerate(TURNED_HEADINGS_DEG, start=1):
        assert abs(math.remainder(yaws[i] - math.radians(deg), 2 * math.pi)) < 1e-6


def test_killed_neighbour_makes_its_neighbours_hold_and_the_restart_reconverges(turned):
    n = turned.notes
    kill_ns, restart_ns = n["kill_ns"], n["restart_ns"]
    latencies = {}
    coast_ends: dict[int, int] = {}
    for i in (1, 2, 4):
        after = [r for r in turned.reports if r.agent_id == i and r.stamp_ns >= kill_ns]
        first = next(r for r in after if r.holding and 3 in r.stale_neighbours)
        latencies[i] = (first.stamp_ns - kill_ns) / 1e9
        # From then on until the restart: holding, naming agent 3; first
        # coasting on its last command with vehicle 3 until its failsafe (agent 3's last state +
        # 0.5 s: before the kill + 0.5 s), then zero horizontal velocity.
        span = [r for r in after if first.stamp_ns <= r.stamp_ns < restart_ns]
        assert all(r.holding and 3 in r.stale_neighbours for r in span)
        coast = [r for r in span if r.coast_body_m_s is not None]
        coast_ends[i] = max((r.stamp_ns for r in coast), default=first.stamp_ns)
        assert coast_ends[i] - kill_ns <= 0.55e9  # (kill_ns: the test's clock, before the signal)
        assert all(r.command_body_m_s[:2] == r.coast_body_m_s[:2] for r in coast)
        assert all(r.command_body_m_s[:2] == [0.0, 0.0] for r in span if r.stamp_ns > coast_ends[i])
    print(f"hold latency after SIGKILL: {latencies}, coasts end {[(e - kill_ns) / 1e9 for e in coast_ends.values()]} s")
    assert max(latencies.values()) < 0.5
    frames = [f for f in turned.harness.truth() if max(coast_ends.values()) + 0.5e9 <= f.stamp_ns < restart_ns]
    assert frames
    for f in frames:
        for v in f.vehicles:
            if v.id != 3:
                assert math.hypot(v.velocity[0], v.velocity[1]) < 1e-6
    rejoin_t = (n["rejoin_ns"] - turned.t0_ns) / 1e9
    print(
        f"restart: max |e| < {RECONVERGED_M} m from t = {n['reconverged_t_s']:.2f} s,"
        f" {n['reconverged_t_s'] - rejoin_t:.2f} s after the start command"
    )
    assert n["reconverged_t_s"] - rejoin_t < 15


def test_agent_without_vehicle_exits_with_a_clear_error(procs, tmp_path):
    fleet = new_fleet()
    base = free_port_base(2)
    proc = procs.start(
        "lonely",
        [PY, "-m", "agent_proc", "--fleet", fleet, "--id", "2", "--agent-port-base", str(base - 1),
         "--plant-port-base", str(base), "--vehicle-timeout", "1.5"],
    )
    assert proc.wait(60) == 1
    log = procs.log("lonely")
    assert re.search(r"no heartbeat from vehicle 2 on udpin:0\.0\.0\.0:\d+", log), log
    assert "gave up after 1.5 s" in log
