"""Faults as scenario data (issue 16): [[faults]] in a scenario, run by `swarm run` on real
processes (plant, 4 agents, recorder, ground station; real Zenoh, real MAVLink), recorded on
swarm/<fleet>/events and read back from the MCAP, report.json and the plot.

- validation: every bad [[faults]] entry is refused at load, naming the key and the value, and
  `swarm run` refuses what it cannot do before anything starts;
- lockstep, stop agent 2 at 5 s / cont at 6 s: the fault gates make the instants exact (the
  events' stamps are t0 + 5 s and t0 + 6 s to the nanosecond, agent 2's last tick is the one at
  5 s, its neighbours hold on the same tick, 5.02 s, agent 4 with them on the next for the fleet
  pause, and all resume on one tick);
- lockstep, kill agent 2 at 8 s without --respawn: the run goes on to its end, exits 3 and
  names agent 2; the death is recorded at the gate instant;
- real time, --respawn, kill agent 2 at 8 s: the agent is started again 1 s after its death,
  is back in the mission and the formation reconverges; exit 0. Real time judges only what a
  loaded machine cannot break (generous bounds); the numbers are printed.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from support import PY, REPO, RunResult, free_port_base, new_fleet

from swarm.errors import ScenarioError
from swarm.formation.scenario import parse_scenario
from swarm.messages import ControlReport, FleetEvent, decode
from swarm.net import keys
from swarm.recording.mcap_io import iter_messages

NS = 1_000_000_000
PERIOD_NS = 20_000_000  # the paper square's 50 Hz
PAPER = (REPO / "scenarios" / "paper_square.toml").read_text()


def _faults(*entries: tuple[float, int, str]) -> str:
    return PAPER + "".join(
        f'\n[[faults]]\nat_s = {at!r}\nagent = {agent}\naction = "{action}"\n' for at, agent, action in entries
    )


# --- validation ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        (_faults((5.0, 2, "pause")), "faults[0].action = 'pause': expected one of kill, stop, cont, restart, isolate, rejoin"),
        (_faults((5.0, 7, "stop")), "faults[0].agent = 7: no such agent (ids 1..4)"),
        (_faults((5.0, 0, "kill")), "faults[0].agent = 0: no such agent"),
        (_faults((-1.0, 2, "kill")), "faults[0].at_s = -1: must lie in [0, duration_s = 20)"),
        (_faults((25.0, 2, "kill")), "faults[0].at_s = 25: must lie in [0, duration_s = 20)"),
        (_faults((6.0, 2, "stop"), (5.0, 2, "cont")), "faults[1].at_s = 5: before faults[0].at_s = 6"),
        (_faults((5.0, 2, "cont")), "faults[0].action = 'cont' on agent 2 at t = 5 s: not stopped"),
        (_faults((5.0, 2, "stop"), (6.0, 2, "stop")), "faults[1].action = 'stop' on agent 2 at t = 6 s: already stopped"),
        (_faults((5.0, 2, "kill"), (6.0, 2, "kill")), "faults[1].action = 'kill' on agent 2 at t = 6 s: already dead"),
        (_faults((5.0, 2, "kill"), (6.0, 2, "cont")), "faults[1].action = 'cont' on agent 2 at t = 6 s: its process is dead"),
        (_faults((5.0, 2, "rejoin")), "faults[0].action = 'rejoin' on agent 2 at t = 5 s: not isolated"),
        (_faults((5.0, 2, "isolate"), (6.0, 3, "rejoin")), "faults[1].action = 'rejoin' on agent 3 at t = 6 s: not isolated"),
        (_faults((5.0, 2, "isolate"), (6.0, 2, "isolate")), "faults[1].action = 'isolate' on agent 2 at t = 6 s: already isolated"),
        (_faults((5.0, 2, "isolate"), (6.0, 2, "rejoin"), (7.0, 2, "rejoin")),
         "faults[2].action = 'rejoin' on agent 2 at t = 7 s: not isolated"),
        (_faults((5.0, 2, "isolate"), (6.0, 2, "kill"), (7.0, 2, "rejoin")),
         "faults[2].action = 'rejoin' on agent 2 at t = 7 s: its process is dead"),
        (_faults((5.0, 2, "isolate"), (6.0, 2, "restart"), (7.0, 2, "rejoin")),
         "faults[2].action = 'rejoin' on agent 2 at t = 7 s: not isolated"),
        (_faults((5.0, 2, "stop"), (6.0, 2, "isolate")), "faults[1].action = 'isolate' on agent 2 at t = 6 s: stopped"),
        (_faults((5.0, 2, "kill"), (6.0, 2, "isolate")), "faults[1].action = 'isolate' on agent 2 at t = 6 s: its process is dead"),
        (PAPER + '\n[[faults]]\nat_s = 5.0\nagent = 2\naction = "kill"\nsignal = 9\n', "faults[0].signal: unknown key"),
        (PAPER + '\n[[faults]]\nat_s = 5.0\naction = "kill"\n', "faults[0].agent: missing required key"),
        (PAPER + '\n[[faults]]\nat_s = "soon"\nagent = 2\naction = "kill"\n', "faults[0].at_s: expected `float`"),
        (PAPER + '\n[[faults]]\nat_s = nan\nagent = 2\naction = "kill"\n', "faults[0].at_s = nan: not a finite number"),
    ],
)
def test_bad_faults_are_refused_naming_key_and_value(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text)
    assert message in str(err.value), str(err.value)


def test_good_faults_parse_in_time_order() -> None:
    sc = parse_scenario(_faults((5.0, 2, "stop"), (6.0, 2, "cont"), (8.0, 3, "kill"), (9.0, 3, "restart")))
    assert [(f.at_s, f.agent, f.action) for f in sc.faults] == [
        (5.0, 2, "stop"), (6.0, 2, "cont"), (8.0, 3, "kill"), (9.0, 3, "restart")
    ]
    assert parse_scenario(PAPER).faults == ()
    sc = parse_scenario(_faults((5.0, 2, "isolate"), (6.0, 3, "isolate"), (7.0, 2, "rejoin"), (8.0, 2, "isolate"),
                                (9.0, 3, "stop"), (9.5, 3, "cont"), (10.0, 3, "rejoin"), (11.0, 2, "kill")))
    assert [f.action for f in sc.faults] == ["isolate", "isolate", "rejoin", "isolate", "stop", "cont", "rejoin", "kill"]


@pytest.mark.parametrize(
    "entries, flags, message",
    [
        ([(8.0, 2, "kill")], ["--lockstep", "--respawn"], "--respawn with --lockstep"),
        ([(8.0, 2, "kill"), (9.0, 2, "restart")], ["--lockstep"], "faults[1].action = 'restart' with --lockstep"),
        ([(8.0, 2, "kill")], ["--duration", "6"], "faults[0].at_s = 8: after the mission's end (--duration 6 s)"),
        ([(8.0, 2, "kill")], ["--secure"], "[[faults]] and --respawn with --secure"),
    ],
)
def test_swarm_run_refuses_what_it_cannot_do_before_anything_starts(
    tmp_path: Path, entries: list, flags: list[str], message: str
) -> None:
    path = tmp_path / "faults.toml"
    path.write_text(_faults(*entries))
    out = tmp_path / "run"
    proc = subprocess.run(
        [PY, "-m", "swarm", "run", str(path), "--out", str(out), *flags],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert not (out / "logs" / "plant.log").exists()  # nothing was started


# --- real runs ---------------------------------------------------------------------------------


def _swarm_run(scenario_text: str, out: Path, duration_s: float, *flags: str, prefix: str) -> RunResult:
    out.mkdir(parents=True, exist_ok=True)
    path = out.parent / f"{out.name}.toml"
    path.write_text(scenario_text)
    fleet = new_fleet(prefix)
    base = free_port_base(8)
    argv = [
        PY, "-m", "swarm", "run", str(path), "--out", str(out), "--duration", f"{duration_s:g}",
        "--fleet", fleet, "--agent-port-base", str(base), "--plant-port-base", str(base + 4), *flags,
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=REPO)
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)


def _events(run: RunResult) -> list[FleetEvent]:
    return [decode(data, FleetEvent) for _topic, _l, _p, data in iter_messages(run.mcap, [keys.fleet_events(run.fleet)])]


def _controls(run: RunResult) -> list[ControlReport]:
    return [decode(d, ControlReport) for _t, _l, _p, d in iter_messages(run.mcap, [f"{keys.fleet_root(run.fleet)}/agent/*/control"])]


def _report(run: RunResult) -> dict:
    return json.loads((run.out / "report.json").read_text())


@pytest.fixture(scope="module")
def stop_cont_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    out = tmp_path_factory.mktemp("faults") / "stop_cont"
    return _swarm_run(_faults((5.0, 2, "stop"), (6.0, 2, "cont")), out, 12, "--lockstep", prefix="fsc")


@pytest.mark.slow
@pytest.mark.lockstep
def test_lockstep_stop_and_cont_happen_at_exact_sim_instants(stop_cont_run: RunResult) -> None:
    run = stop_cont_run
    report = _report(run)
    t0 = report["t0_ns"]
    events = _events(run)
    faults = [(e.stamp_ns - t0, e.kind, e.agent, e.action) for e in events]
    assert faults == [(5 * NS, "fault", 2, "stop"), (6 * NS, "fault", 2, "cont")], faults
    assert [e.t_s for e in events] == [5.0, 6.0]
    # Recorded on the sim timeline: the MCAP log time is the event's own sim instant.
    logged = [log for _t, log, _p, _d in iter_messages(run.mcap, [keys.fleet_events(run.fleet)])]
    assert logged == [e.stamp_ns for e in events]
    # Agent 2's last tick before the stop is the gate's instant; it ticks again only from the cont.
    controls = _controls(run)
    ticks2 = sorted(c.stamp_ns - t0 for c in controls if c.agent_id == 2)
    assert max(t for t in ticks2 if t <= 6 * NS) == 5 * NS, [t / NS for t in ticks2 if 4.9 * NS < t < 6.5 * NS]
    # Every other agent ticks on through the stop, the tick at the gate and the next one included.
    for i in (1, 3, 4):
        ticks = {c.stamp_ns - t0 for c in controls if c.agent_id == i}
        assert {5 * NS - PERIOD_NS, 5 * NS, 5 * NS + PERIOD_NS, 6 * NS, 6 * NS + PERIOD_NS} <= ticks, i
    # Its neighbours (1 and 3; 4 is not one) hold on the very next tick, for the same reason;
    # agent 4 holds with them for the fleet pause (it hears their wish of that tick on the next
    # one), and the whole fleet resumes on one tick (the pause's common resume instant).
    holds: dict[int, int] = {}
    reasons: dict[int, str] = {}
    resumes: dict[int, int] = {}
    for c in sorted(controls, key=lambda c: c.stamp_ns):
        t = c.stamp_ns - t0
        if t > 5 * NS and c.holding and c.agent_id not in holds:
            holds[c.agent_id], reasons[c.agent_id] = t, c.hold_reason
        if c.agent_id in holds and not c.holding and c.agent_id not in resumes:
            resumes[c.agent_id] = t
    print(f"holds {holds}, resumes {resumes}")
    assert holds.get(1) == holds.get(3) == 5 * NS + PERIOD_NS, holds
    assert all("neighbours [2]" in reasons[i] for i in (1, 3)), reasons
    assert holds.get(4) == 5 * NS + 2 * PERIOD_NS and reasons[4].startswith("fleet pause"), (holds, reasons)
    assert 6 * NS < resumes[1] and resumes[1] == resumes[3] == resumes[4], resumes
    # report.json lists the events and the incident; the plot was drawn.
    section = report["faults"]
    assert [(e["t_s"], e["kind"], e["action"]) for e in section["events"]] == [(5.0, "fault", "stop"), (6.0, "fault", "cont")]
    (inc,) = section["incidents"]
    assert inc["what"] == "stop" and inc["back_after_s"] == pytest.approx(1.0)
    print(f"stop/cont: reconverged {inc['reconverged_after_s']} s after the stop; exit {run.returncode}")
    assert inc["reconverged_after_s"] is not None
    assert (run.out / "formation.png").stat().st_size > 10_000
    assert "event t = 5.000 s: fault agent2 stop" in run.stdout


@pytest.mark.slow
@pytest.mark.lockstep
def test_events_are_marked_in_the_plot(stop_cont_run: RunResult) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from swarm.recording.plot import _event_marks
    from swarm.recording.rundata import load_run

    data = load_run(stop_cont_run.mcap)
    fig, axes = plt.subplots(1, 2)
    try:
        _event_marks(list(axes), data)
        for ax in axes:
            assert sorted(round(line.get_xdata()[0], 6) for line in ax.get_lines()) == [5.0, 6.0]
        assert [t.get_text().strip() for t in axes[-1].texts] == ["stop agent2", "cont agent2"]
    finally:
        plt.close(fig)


@pytest.mark.slow
@pytest.mark.lockstep
def test_lockstep_kill_without_respawn_goes_on_and_names_the_dead(tmp_path: Path) -> None:
    run = _swarm_run(_faults((8.0, 2, "kill")), tmp_path / "kill", 12, "--lockstep", prefix="fkl")
    assert run.returncode == 3, run.stderr[-2000:]
    assert "died: agent2 died (fault faults[0]: kill, exit code -9) at t = 8.00 s: not recovered" in run.stdout
    assert "process(es) died and did not come back: agent2" in run.stderr
    report = _report(run)
    t0 = report["t0_ns"]
    kinds = [(e.kind, e.agent, e.stamp_ns - t0, e.exit_code) for e in _events(run)]
    assert kinds == [("fault", 2, 8 * NS, None), ("exit", 2, 8 * NS, -9)], kinds
    # The run went on to its end: the survivors ticked through the mission, the ground station
    # finished it (exit 0), the truth covers it.
    codes = json.loads((run.out / "logs" / "exit_codes.json").read_text())
    assert codes["ground"] == 0 and codes["agent2"] == -9, codes
    last = {c.agent_id: c.stamp_ns - t0 for c in _controls(run)}
    assert all(last[i] >= 12 * NS for i in (1, 3, 4)), last
    assert report["duration_s"] >= 12.0
    assert report["faults"]["deaths"][0]["process"] == "agent2"


@pytest.mark.slow
def test_respawn_brings_a_killed_agent_back_and_the_run_exits_0(tmp_path: Path) -> None:
    run = _swarm_run(_faults((8.0, 2, "kill")), tmp_path / "respawn", 20, "--respawn", "--converge-tol", "0.25",
                     prefix="frs")
    report = _report(run)
    events = _events(run)
    kinds = [(e.kind, e.process) for e in events]
    assert kinds == [("fault", "agent2"), ("exit", "agent2"), ("respawn", "agent2"), ("recovered", "agent2")], kinds
    died, respawned = events[1], events[2]
    # --respawn waits 1 s after the death (the launcher polls every 0.1 s).
    assert 1.0 <= (respawned.stamp_ns - died.stamp_ns) / NS < 2.0
    (inc,) = report["faults"]["incidents"]
    print(f"respawn: back {inc['back_after_s']} s after the kill, reconverged {inc['reconverged_after_s']} s after it"
          " (the acceptance: < 5 s)")
    assert inc["back_after_s"] is not None and inc["reconverged_after_s"] is not None
    assert inc["reconverged_after_s"] < 15.0  # a loaded machine's bound; the number is printed
    assert run.returncode == 0, run.stderr[-2000:]
    assert "recovered at t =" in run.stdout
    assert (run.out / "logs" / "agent2.1.log").exists()


@pytest.mark.slow
def test_real_time_stop_cont_and_restart(tmp_path: Path) -> None:
    """Real time, no --respawn: agent 4 hung for 1 s (past its vehicle's offboard-loss timer: it
    recovers by itself), agent 3 restarted (a new process at once, brought back by the ground
    station's rejoiner). Only what a loaded machine cannot break is asserted."""
    entries = [(5.0, 4, "stop"), (6.0, 4, "cont"), (9.0, 3, "restart")]
    run = _swarm_run(_faults(*entries), tmp_path / "rt", 20, "--converge-tol", "0.25", prefix="frt")
    events = _events(run)
    kinds = [(e.kind, e.process, e.action) for e in events]
    assert kinds == [
        ("fault", "agent4", "stop"), ("fault", "agent4", "cont"), ("fault", "agent3", "restart"),
        ("exit", "agent3", ""), ("respawn", "agent3", ""), ("recovered", "agent3", ""),
    ], kinds
    # Applied on the wall clock after t0 + at_s: never early, late by the loop's poll and stalls.
    for ev, (at, _agent, _action) in zip(events[:3], entries, strict=True):
        assert at <= ev.t_s < at + 1.0, (ev.t_s, at)
    assert events[3].exit_code == -9
    incidents = _report(run)["faults"]["incidents"]
    print(f"incidents: {incidents}")
    assert [(i["what"], i["agent"]) for i in incidents] == [("stop", 4), ("restart", 3)]
    assert all(i["reconverged_after_s"] is not None for i in incidents), incidents
    assert run.returncode == 0, run.stderr[-2000:]
    assert "died: agent3 died (fault faults[2]: restart, exit code -9)" in run.stdout


@pytest.mark.slow
def test_real_time_kill_without_respawn_goes_on_and_names_the_dead(tmp_path: Path) -> None:
    """Real time: the ground station finishes the mission and stops the survivors (the dead
    agent cannot ack), the run exits 3 and names agent 2."""
    run = _swarm_run(_faults((6.0, 2, "kill")), tmp_path / "rtkill", 12, "--converge-tol", "0.25", prefix="frk")
    assert run.returncode == 3, run.stderr[-2000:]
    assert "died: agent2 died (fault faults[0]: kill, exit code -9)" in run.stdout
    assert "not recovered" in run.stdout
    codes = json.loads((run.out / "logs" / "exit_codes.json").read_text())
    assert codes["ground"] == 0 and codes["agent2"] == -9, codes
    assert [(e.kind, e.process) for e in _events(run)] == [("fault", "agent2"), ("exit", "agent2")]
    assert _report(run)["duration_s"] > 11.5  # to the mission's end (the stop comes on the wall clock)


# --- the pieces, without processes ---------------------------------------------------------------


def test_gate_instants_round_up_to_the_step_grid() -> None:
    from swarm.commands.faults import gate_instants_ns
    from swarm.formation.faults import Fault

    faults = (Fault(0, 5.0, 2, "stop"), Fault(1, 6.01, 2, "cont"), Fault(2, 6.0, 3, "kill"))
    t0 = 1_000 * NS
    assert gate_instants_ns(t0, faults, PERIOD_NS) == [t0 + 5 * NS, t0 + 6 * NS + PERIOD_NS, t0 + 6 * NS]


def test_fault_gates_arm_hold_and_release() -> None:
    from sitl_plant.gates import FaultGates
    from swarm.messages import LockstepGate

    gates = FaultGates(gated=True)
    assert not gates.armed
    refused = gates.handle(LockstepGate(op="arm", at_ns=[5, 50]), now_ns=10)
    assert not refused.ok and "already past" in refused.reason and not gates.armed
    assert gates.handle(LockstepGate(op="arm", at_ns=[50, 70]), now_ns=10).ok and gates.armed
    assert gates.due(40) is None and gates.due(50) == 50
    assert gates.take_release(50) is None  # held until released
    assert not gates.handle(LockstepGate(op="release", gate_ns=60), now_ns=50).ok
    assert gates.handle(LockstepGate(op="release", gate_ns=50, leave=[2], mute=[2]), now_ns=50).ok
    release = gates.take_release(50)
    assert release is not None and release.leave == [2] and release.mute == [2]
    assert gates.handle(LockstepGate(op="release", gate_ns=50, leave=[2]), now_ns=50).ok  # a retry
    assert gates.due(60) is None and gates.due(70) == 70
    assert FaultGates(gated=False).armed  # without --lockstep-gated nothing waits
