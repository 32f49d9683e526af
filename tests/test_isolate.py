"""Issue 16's isolate / rejoin faults on a whole `swarm run` (plant, 4 agents, recorder, ground
station; real processes, real Zenoh, real MAVLink), in lockstep so that the numbers are the
fleet's, not the machine's.

The paper square, agent 2 isolated at 8 s and rejoined at 11 s (its Zenoh session closed and
opened again, agent_proc.isolation): during the isolation its liveliness is gone (its neighbours
hold for "neighbour 2 not alive") and nothing of it is recorded, its vehicle stays in the lockstep
barrier (the agent still ticks), the fleet pauses (the fleet-wide pause) and resumes on one tick
after the rejoin, the run exits 0 and the formation reconverges: the report's steady state (the
last half of a 30 s mission, 15-30 s) is below 0.05 m. The same faults in real time, judged
only on what a loaded machine cannot break.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from support import PY, REPO, RunResult, free_port_base, new_fleet

from swarm.errors import ScenarioError
from swarm.formation.scenario import load_scenario
from swarm.messages import ControlReport, FleetEvent, decode
from swarm.net import keys
from swarm.recording.mcap_io import iter_messages

NS = 1_000_000_000
PERIOD_NS = 20_000_000  # the paper square's 50 Hz
ISOLATE_S, REJOIN_S = 8.0, 11.0
DURATION_S = 30.0
PAPER = (REPO / "scenarios" / "paper_square.toml").read_text()


def _scenario() -> str:
    return PAPER + "".join(
        f'\n[[faults]]\nat_s = {at!r}\nagent = 2\naction = "{action}"\n'
        for at, action in ((ISOLATE_S, "isolate"), (REJOIN_S, "rejoin"))
    )


@pytest.fixture(scope="module")
def isolate_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    root = tmp_path_factory.mktemp("isolate")
    path = root / "isolate.toml"
    path.write_text(_scenario())
    out = root / "run"
    fleet = new_fleet("fis")
    base = free_port_base(8)
    # swarm run stops every process it started, also when it fails.
    proc = subprocess.run(
        [PY, "-m", "swarm", "run", str(path), "--lockstep", "--out", str(out), "--duration", f"{DURATION_S:g}",
         "--fleet", fleet, "--agent-port-base", str(base), "--plant-port-base", str(base + 4)],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    return RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)


def _report(run: RunResult) -> dict:
    return json.loads((run.out / "report.json").read_text())


def _agent2_stamps(run: RunResult, what: str) -> list[int]:
    """Log times (sim time in lockstep) of everything agent 2 published on agent/2/<what>."""
    topic = f"{keys.fleet_root(run.fleet)}/agent/2/{what}"
    return [log for _t, log, _p, _d in iter_messages(run.mcap, [topic])]


@pytest.mark.slow
@pytest.mark.lockstep
def test_isolated_agent_is_gone_the_fleet_pauses_and_reconverges_after_the_rejoin(isolate_run: RunResult) -> None:
    run = isolate_run
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    report = _report(run)
    t0 = report["t0_ns"]
    # The events, at the gate instants exactly.
    events = [decode(d, FleetEvent) for _t, _l, _p, d in iter_messages(run.mcap, [keys.fleet_events(run.fleet)])]
    assert [(e.stamp_ns - t0, e.kind, e.agent, e.action) for e in events] == [
        (int(ISOLATE_S * NS), "fault", 2, "isolate"), (int(REJOIN_S * NS), "fault", 2, "rejoin"),
    ], events
    # Nothing of agent 2 crossed the wire while it was isolated; it publishes again after the rejoin.
    lo, hi = t0 + int(ISOLATE_S * NS), t0 + int(REJOIN_S * NS)
    for what in ("state", "control", "status", "pause"):
        stamps = _agent2_stamps(run, what)
        inside = [(s - t0) / NS for s in stamps if lo < s < hi]
        assert not inside, (what, inside[:5])
        assert any(s > hi for s in stamps), what
        assert any(s <= lo for s in stamps), what
    # Its liveliness was gone: its neighbours (1 and 3) held for it on the tick after the
    # isolation, "not alive"; agent 4 (not a neighbour) held for the fleet pause.
    controls = [decode(d, ControlReport) for _t, _l, _p, d in iter_messages(run.mcap, [f"{keys.fleet_root(run.fleet)}/agent/*/control"])]
    controls.sort(key=lambda c: c.stamp_ns)
    first_hold: dict[int, ControlReport] = {}
    resumed: dict[int, int] = {}
    for c in controls:
        if c.stamp_ns <= lo:
            continue
        if c.holding and c.agent_id not in first_hold:
            first_hold[c.agent_id] = c
        if c.agent_id in first_hold and not c.holding and c.agent_id not in resumed:
            resumed[c.agent_id] = c.stamp_ns - t0
    print({a: ((c.stamp_ns - t0) / NS, c.hold_reason) for a, c in first_hold.items()}, resumed)
    for i in (1, 3):
        assert first_hold[i].stamp_ns == lo + PERIOD_NS, (i, first_hold[i].stamp_ns - t0)
        assert "neighbour 2 not alive" in first_hold[i].hold_reason, first_hold[i].hold_reason
    assert first_hold[4].hold_reason.startswith("fleet pause"), first_hold[4].hold_reason
    # The fleet-wide pause: one pause, from the isolation to after the rejoin; all four resume on
    # one tick (agent 2 too: it held on its own, its neighbours silent, and never left the mission).
    (pause,) = report["pauses"]
    print(f"pause: {pause}")
    assert pause["start_s"] == pytest.approx(ISOLATE_S + PERIOD_NS / NS) and "neighbours [2]" in pause["cause"], pause
    assert pause["end_s"] is not None and REJOIN_S < pause["end_s"] < REJOIN_S + 2.0, pause
    assert set(resumed) == {1, 2, 3, 4} and len(set(resumed.values())) == 1, resumed
    # Its vehicle stayed in the lockstep barrier, flown by agent 2 all along (no failsafe, no
    # recovery: the ground station's rejoiner is off in lockstep).
    assert report["lockstep"]["dropped_vehicles"] == [], report["lockstep"]
    agent2 = (run.out / "logs" / "agent2.log").read_text()
    assert "isolated: Zenoh session closed" in agent2 and "rejoined: endpoints declared again" in agent2
    assert "left OFFBOARD" not in agent2 and "-> error" not in agent2
    # Reconverged: the report's numbers.
    (inc,) = report["faults"]["incidents"]
    assert inc["what"] == "isolate" and inc["back_after_s"] == pytest.approx(REJOIN_S - ISOLATE_S), inc
    steady = report["formation"]["steady_state_max_abs_error_m"]
    judged = report["faults"]["judged"]
    print(f"isolate/rejoin: pause {pause['start_s']}-{pause['end_s']} s, reconverged {inc['reconverged_after_s']} s"
          f" after the isolation, steady state {steady:.5f} m from {report['formation']['steady_state_from_s']} s,"
          f" judged {judged}")
    assert report["formation"]["steady_state_from_s"] >= REJOIN_S
    assert steady < 0.05
    assert judged is not None and judged["steady_state_max_abs_error_m"] < 0.05
    assert "event t = 8.000 s: fault agent2 isolate faults[0]" in run.stdout


@pytest.mark.slow
@pytest.mark.lockstep
def test_isolate_and_rejoin_are_marked_in_the_plot(isolate_run: RunResult) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from swarm.recording.plot import _event_marks
    from swarm.recording.rundata import load_run

    assert (isolate_run.out / "formation.png").stat().st_size > 10_000
    data = load_run(isolate_run.mcap)
    fig, axes = plt.subplots(1, 2)
    try:
        _event_marks(list(axes), data)
        for ax in axes:
            assert sorted(round(line.get_xdata()[0], 6) for line in ax.get_lines()) == [ISOLATE_S, REJOIN_S]
        assert [t.get_text().strip() for t in axes[-1].texts] == ["isolate agent2", "rejoin agent2"]
    finally:
        plt.close(fig)


@pytest.mark.slow
def test_real_time_isolate_and_rejoin(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Real time, the same faults: only what a loaded machine cannot break is asserted (the
    numbers are printed). The ground station's rejoiner sees agent 2 leave and come back, finds
    it running the mission with the same t0 and configuration, and leaves it alone."""
    root = tmp_path_factory.mktemp("isolate_rt")
    path = root / "isolate.toml"
    path.write_text(_scenario())
    out = root / "run"
    fleet = new_fleet("fir")
    base = free_port_base(8)
    proc = subprocess.run(
        [PY, "-m", "swarm", "run", str(path), "--out", str(out), "--duration", "20", "--converge-tol", "0.25",
         "--fleet", fleet, "--agent-port-base", str(base), "--plant-port-base", str(base + 4)],
        capture_output=True, text=True, timeout=600, cwd=REPO,
    )
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    run = RunResult(out, proc.returncode, proc.stdout, proc.stderr, fleet)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    events = [decode(d, FleetEvent) for _t, _l, _p, d in iter_messages(run.mcap, [keys.fleet_events(run.fleet)])]
    assert [(e.kind, e.agent, e.action) for e in events] == [("fault", 2, "isolate"), ("fault", 2, "rejoin")]
    for ev, at in zip(events, (ISOLATE_S, REJOIN_S), strict=True):
        assert ev.t_s is not None and at <= ev.t_s < at + 1.0, (ev.t_s, at)
    # Between the two signals agent 2 published next to nothing: only what went out before it
    # acted on the first (its next tick; a stalled process publishes nothing either). 50 Hz
    # would be ~150 states.
    lo, hi = events[0].stamp_ns, events[1].stamp_ns
    states = _agent2_stamps(run, "state")
    inside = [s for s in states if lo < s < hi]
    print(f"agent 2 states recorded between the isolate and the rejoin: {len(inside)}"
          f" (the last {(max(inside) - lo) / NS if inside else 0:.3f} s after the isolate)")
    assert len(inside) < 30
    assert any(s > hi for s in states)
    ground = (run.out / "logs" / "ground.log").read_text()
    assert "agent 2 lost (liveliness)" in ground and "agent 2 is back (liveliness)" in ground
    (inc,) = _report(run)["faults"]["incidents"]
    print(f"real time: back {inc['back_after_s']} s after the isolate, reconverged {inc['reconverged_after_s']} s"
          f" after it; pauses {_report(run)['pauses']}")
    assert inc["what"] == "isolate" and inc["reconverged_after_s"] is not None


def test_isolate_with_reform_is_refused_naming_the_fault(tmp_path: Path) -> None:
    """scenarios/octahedron_rejoin_3d.toml with its stop / cont of agent 6 made an isolate / rejoin:
    refused before anything starts. Flown in the S14 rehearsal (2026-12-22), agent 5 waited 5 s
    for the rejoined agent 6's states after the 11 s switch gave them an edge (the new session had
    no link to agent 5 yet) and the survivors' sub-shape was 0.20 m off."""
    text = (REPO / "scenarios" / "octahedron_rejoin_3d.toml").read_text()
    assert text.count('action = "stop"') == 1 and text.count('action = "cont"') == 1
    path = tmp_path / "octahedron_isolate.toml"
    path.write_text(text.replace('action = "stop"', 'action = "isolate"').replace('action = "cont"', 'action = "rejoin"'))
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.action = 'isolate': not supported with recovery"):
        load_scenario(path)



def test_a_fault_scenario_with_isolate_and_rejoin_is_accepted_by_swarm_run_checks() -> None:
    """`swarm run`'s own checks (before anything starts) take isolate / rejoin, in lockstep too."""
    import argparse

    from swarm.commands.faults import check_fault_run
    from swarm.formation.scenario import parse_scenario

    scenario = parse_scenario(_scenario())
    for lockstep in (False, True):
        args = argparse.Namespace(lockstep=lockstep, respawn=False, secure=False, tls=False)
        check_fault_run(args, scenario, DURATION_S)
    assert [f.action for f in scenario.faults] == ["isolate", "rejoin"]
