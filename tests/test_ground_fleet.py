"""Ground station against a real fleet: SITL plant + 4 agent processes, shared by the module.

The tests run in file order on one fleet (a module-scoped fixture keeps the budget: one plant,
one set of agents): refusals and missing agents first (nothing flies), then an upload with the
design record on the wire, then a full `swarm-ground run` during which an agent is SIGKILLed
and restarted (it must rejoin with the same t0), the monitor is run under a pseudo-terminal
and through a pipe, the fleet is held (every vehicle still within 0.5 s of the acks) and
resumed; then an unacked command (exit 4) and an interrupted run (stop sent first, exit 130).
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
from harness import FleetHarness
from support import PY, REPO, Procs, new_fleet, wait_for
from test_ground import run_under_pty

from ground_station import GroundStation, UploadFailed, prepare_mission, upload_mission
from ground_station.app import NotConfigured, start_mission
from ground_station.monitor import CLEAR_SCREEN
from ground_station.results import EXIT_AGENTS, EXIT_NOT_ACKED
from swarm.messages import ConfigEdge, DesignRecord, MuComponents, decode
from swarm.net import keys, transport

pytestmark = pytest.mark.slow

NS = 1_000_000_000
RUN_DURATION_S = 18.0

SQUARE = """
name = "ground-square"
duration_s = 20.0
[formation]
positions = [[0, 0], [15, 0], [15, 15], [0, 15]]
edges = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]
gain = 3.0
[motion]
velocity = [0.0, 0.0]
angular_velocity = 0.1
[scaling]
kind = "sine"
amplitude = 0.15
omega = 0.6
[initial]
perturbation_m = 1.0
seed = 3
headings_deg = "random"
[agents]
rate_hz = 50
"""

PENTAGON = """
name = "ground-pentagon"
duration_s = 10.0
[formation]
positions = [[0, 0], [10, 0], [13, 9], [5, 15], [-3, 9]]
edges = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1], [1, 3], [1, 4]]
gain = 3.0
[motion]
velocity = [0.0, 0.0]
angular_velocity = 0.0
[scaling]
kind = "none"
"""

TRIANGLE = """
name = "ground-triangle"
duration_s = 10.0
[formation]
positions = [[0, 0], [12, 0], [6, 10]]
edges = [[1, 2], [2, 3], [3, 1]]
gain = 3.0
[motion]
velocity = [0.0, 0.0]
angular_velocity = 0.0
[scaling]
kind = "none"
"""


class Fleet:
    """The module's fleet: harness (plant + agents) and scenario files."""

    def __init__(self, harness: FleetHarness, scenarios: dict[str, Path], procs: Procs) -> None:
        self.h = harness
        self.fleet = harness.fleet
        self.scenarios = scenarios
        self.procs = procs

    def ground(self, *args: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess[str]:
        argv = [PY, "-m", "ground_station", *args, "--fleet", self.fleet]
        return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def gfleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    root = tmp_path_factory.mktemp("ground_fleet")
    scenarios = {}
    for name, text in (("square", SQUARE), ("pentagon", PENTAGON), ("triangle", TRIANGLE)):
        path = root / f"{name}.toml"
        path.write_text(text)
        scenarios[name] = path
    procs = Procs(root)
    try:
        with FleetHarness(procs, scenario=scenarios["square"], fleet=new_fleet("g")) as harness:
            harness.start_plant()
            harness.start_agents()
            harness.wait_state("waiting_config", timeout_s=60)
            yield Fleet(harness, scenarios, procs)
    finally:
        procs.close()


def test_refused_upload_blocks_the_start(gfleet: Fleet) -> None:
    mission = prepare_mission(gfleet.scenarios["square"], gfleet.fleet)
    bad = dict(mission.configs)
    foreign = ConfigEdge(edge=6, tail=2, head=4, d_star_m=15.0, mu=MuComponents())
    bad[3] = msgspec.structs.replace(bad[3], edges=[*bad[3].edges, foreign])
    with GroundStation.open(gfleet.fleet) as station:
        with pytest.raises(UploadFailed) as exc:
            upload_mission(station, mission, wait_agents_s=20, configs=bad)
        report = exc.value.report
        assert [(r.agent_id, r.result) for r in report.results] == [
            (1, "acked"), (2, "acked"), (3, "refused"), (4, "acked"),
        ]
        assert str(exc.value) == "agent 3 refused: edge 6 (2->4) is not incident to agent 3"
        # The start that would follow is refused too: agent 3 has no configuration.
        with pytest.raises(NotConfigured, match=r"agent 3 not configured \(waiting_config\)"):
            start_mission(station, mission.agent_ids, ready_timeout_s=5, start_delay_s=1)
    cli = gfleet.ground("start", str(gfleet.scenarios["square"]), "--wait-agents", "10")
    assert cli.returncode == EXIT_AGENTS, cli.stdout + cli.stderr
    assert cli.stderr.strip().splitlines()[-1] == (
        "swarm-ground: agent 3 not configured (waiting_config): upload a scenario first"
    )
    assert gfleet.h.status(3).state == "waiting_config"  # nothing took off
    assert all(gfleet.h.status(i).state == "configured" for i in (1, 2, 4))


def test_missing_agent_refused_extra_agent_reported(gfleet: Fleet) -> None:
    five = gfleet.ground("start", str(gfleet.scenarios["pentagon"]), "--wait-agents", "1")
    assert five.returncode == EXIT_AGENTS
    assert five.stderr.strip().splitlines()[-1] == (
        f"swarm-ground: agent 5 missing: no agent 5 in fleet {gfleet.fleet!r}"
    )
    three = gfleet.ground("upload", str(gfleet.scenarios["triangle"]))
    assert three.returncode == 0, three.stderr
    assert (
        f"note: agent 4 is alive in fleet {gfleet.fleet!r} but not in the scenario" in three.stderr
    )
    assert sum(" acked " in f"{line} " for line in three.stdout.splitlines()) == 3


def test_upload_acked_and_design_published(gfleet: Fleet) -> None:
    received: list[bytes] = []
    with transport.open_session() as session:
        sub = session.declare_subscriber(
            keys.ground_design(gfleet.fleet), lambda s: received.append(s.payload.to_bytes())
        )
        time.sleep(0.3)  # let the subscription propagate to the (future) publisher's peers
        up = gfleet.ground("upload", str(gfleet.scenarios["square"]))
        wait_for(lambda: received, 5, "the design record")
        sub.undeclare()
    assert up.returncode == 0, up.stderr
    rows = [line.split() for line in up.stdout.splitlines() if re.match(r"\s+\d\s+acked", line)]
    assert [r[0] for r in rows] == ["1", "2", "3", "4"]
    round_trips_ms = [float(r[2]) for r in rows]
    print(f"upload round trips (ms): {round_trips_ms}")
    record = decode(received[-1], DesignRecord)
    assert record.fleet == gfleet.fleet and record.scenario == "ground-square"
    assert len(record.positions) == 4 and [(e.tail, e.head) for e in record.edges] == [
        (1, 2), (2, 3), (3, 1), (4, 3), (4, 1),
    ]
    wait_for(lambda: all(gfleet.h.status(i).state == "configured" for i in (1, 2, 3, 4)), 5,
             "every agent configured")


def _speeds(frame) -> list[float]:
    return [math.sqrt(sum(c * c for c in v.velocity)) for v in frame.vehicles]


def test_run_with_rejoin_monitor_hold_resume(gfleet: Fleet) -> None:
    h = gfleet.h
    run = gfleet.procs.start(
        "ground_run",
        [PY, "-m", "ground_station", "run", str(gfleet.scenarios["square"]), "--fleet", gfleet.fleet,
         "--duration", f"{RUN_DURATION_S:g}"],
    )
    try:
        h.wait_state("running", timeout_s=60)
        t0 = h.status(1).mission_t0_ns
        assert t0 is not None and all(h.status(i).mission_t0_ns == t0 for i in (1, 2, 3, 4))
        config_id = h.status(1).config_id

        # Monitor: a pseudo-terminal gets the full-screen table, a pipe gets plain lines.
        argv = [PY, "-m", "ground_station", "monitor", "--fleet", gfleet.fleet, "--duration", "2"]
        piped = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        code, screen = run_under_pty(argv)
        out, err = piped.communicate(timeout=30)
        assert code == 0, screen
        assert CLEAR_SCREEN in screen and "\x1b[H" in screen
        assert re.search(r"agent\s+state\s+loop Hz\s+data age ms", screen)
        assert re.search(r"edge\s+tail->head\s+desired m\s+measured m\s+error m", screen)
        assert re.search(r"\n\s*1\s+running\s+\d", screen.replace("\x1b[K", ""))
        assert piped.returncode == 0, err
        assert "\x1b" not in out
        lines = out.splitlines()
        assert lines and all(" | agents: " in line for line in lines)
        assert any("agents: 4 running" in line and "max |e|" in line for line in lines)

        # Crash agent 2; the run's ground station reconfigures it and it rejoins with t0.
        kill_ns = h.kill(2)
        h.restart(2)

        def rejoined() -> bool:
            st = h.status(2)
            return (
                st is not None and st.stamp_ns > kill_ns and st.state == "running"
                and st.mission_t0_ns == t0
            )

        wait_for(rejoined, 40, "agent 2 to rejoin the mission")
        rejoin_s = (h.status(2).stamp_ns - kill_ns) / NS
        print(f"agent 2 back in the mission {rejoin_s:.1f} s after the SIGKILL")
        assert h.status(2).config_id == config_id
        wait_for(lambda: all(h.status(i).state == "running" for i in (1, 2, 3, 4)), 10,
                 "every agent running again")

        # Hold from a second ground station (no scenario): every vehicle still within 0.5 s.
        with GroundStation.open(gfleet.fleet) as station:
            ids = station.discover_agents(5.0)
            assert ids == {1, 2, 3, 4}
            hold = station.require_acked(station.command("hold", None, expect=ids))
        acked_ns = hold.last_ack_ns
        assert acked_ns is not None
        wait_for(lambda: h.truth() and h.truth()[-1].stamp_ns > acked_ns + int(1.0 * NS), 10,
                 "truth 1 s after the hold")
        frames = [f for f in h.truth() if acked_ns + NS // 2 <= f.stamp_ns <= acked_ns + NS]
        assert len(frames) > 5
        worst = max(max(_speeds(f)) for f in frames)
        first_still = min(
            (f.stamp_ns for f in h.truth() if f.stamp_ns >= acked_ns and max(_speeds(f)) < 0.05),
            default=None,
        )
        print(
            f"hold: max speed {worst:.4f} m/s over [0.5, 1.0] s after the acks; still"
            f" {(first_still - acked_ns) / 1e6 if first_still else float('nan'):.0f} ms after"
            f" the last ack (acks {[round(r.latency_ms or 0, 1) for r in hold.results]} ms)"
        )
        assert worst < 0.05
        wait_for(lambda: all(h.status(i).state == "holding" for i in (1, 2, 3, 4)), 5,
                 "every agent holding")

        # Resume through the CLI (no scenario): the mission clock stood through the hold (a
        # ground hold is a fleet pause) and goes on from where it stopped.
        resume_sent_ns = time.time_ns()
        resumed = gfleet.ground("resume", "--wait-agents", "5")
        assert resumed.returncode == 0, resumed.stderr
        assert sum(" acked" in line for line in resumed.stdout.splitlines()) == 4
        wait_for(lambda: all(h.status(i).state == "running" for i in (1, 2, 3, 4)), 5,
                 "every agent running after resume")
        wait_for(lambda: max(_speeds(h.truth()[-1])) > 0.1, 5, "the formation moving again")
        reports = h.controls(1)
        held = {r.t_s for r in reports if acked_ns + NS // 2 <= r.stamp_ns <= resume_sent_ns}
        assert len(held) == 1, sorted(held)[:5]  # the clock stood
        flying = next(r for r in reports if r.stamp_ns > resume_sent_ns and not r.holding)
        report = reports[-1]
        assert flying.t_s == pytest.approx(held.pop(), abs=0.05)  # on from where it stopped
        assert report.t_s == pytest.approx(flying.t_s + (report.stamp_ns - flying.stamp_ns) / NS, abs=0.05)
        assert report.t_s == pytest.approx((report.stamp_ns - report.mission_t0_ns) / NS, abs=1e-6)
        assert (report.mission_t0_ns - t0) / NS >= (resume_sent_ns - acked_ns) / NS - 0.1

        run.wait(RUN_DURATION_S + 60)
        log = gfleet.procs.log("ground_run")
        assert run.returncode == 0, log
        assert "agent 2 rejoined the mission (same t0)" in log
        assert "mission done" in log and re.search(r"stop \(stop-", log)
        wait_for(lambda: all(h.status(i).state == "stopped" for i in (1, 2, 3, 4)), 5,
                 "every agent stopped")
    finally:
        gfleet.procs.stop(run)


def test_command_refused_exits_4(gfleet: Fleet) -> None:
    held = gfleet.ground("hold", "--wait-agents", "5")
    assert held.returncode == EXIT_NOT_ACKED
    assert "agent 1 refused hold: not running (state stopped)" in held.stderr


def test_interrupted_run_stops_the_fleet_first(gfleet: Fleet) -> None:
    h = gfleet.h
    run = gfleet.procs.start(
        "ground_run_int",
        [PY, "-m", "ground_station", "run", str(gfleet.scenarios["square"]), "--fleet", gfleet.fleet,
         "--duration", "60"],
    )
    try:
        wait_for(lambda: all(h.status(i).state in ("running", "holding") for i in (1, 2, 3, 4)),
                 60, "the second run to start")
        run.signal(signal.SIGINT)
        run.wait(30)
        log = gfleet.procs.log("ground_run_int")
        assert run.returncode == 130, log
        assert "swarm-ground: interrupted: stop sent to agents 1, 2, 3, 4" in log
        wait_for(lambda: all(h.status(i).state == "stopped" for i in (1, 2, 3, 4)), 5,
                 "every agent stopped after the interrupt")
    finally:
        gfleet.procs.stop(run)
