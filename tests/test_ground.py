"""Ground station, pure parts: result tables, one-line reasons, exit codes, fleet matching,
formation measurements, the monitor's snapshot and rendering, CLI usage errors."""

from __future__ import annotations

import io
import math
import subprocess

import numpy as np
import pytest
from support import PY, REPO, new_fleet

from ground_station.__main__ import build_parser, main
from ground_station.monitor import (
    CLEAR_SCREEN,
    HOME,
    Screen,
    progress_bar,
    render_screen,
    summary_line,
)
from ground_station.results import (
    EXIT_AGENTS,
    EXIT_FAILURE,
    EXIT_NOT_ACKED,
    EXIT_USAGE,
    AgentsMissing,
    CommandNotAcked,
    CommandReport,
    CommandResult,
    NoAgents,
    UploadFailed,
    UploadReport,
    UploadResult,
    exit_code_of,
    format_table,
    match_fleet,
)
from ground_station.snapshot import angular_velocity, build_snapshot, geodetic_to_local_ned
from swarm.errors import (
    DesignError,
    NoAgentError,
    RigidityError,
    ScalingError,
    ScenarioError,
    TransportError,
)
from swarm.geo import Geodetic, ned_scales, ned_to_geodetic
from swarm.messages import (
    AgentState,
    AgentStatus,
    ControlReport,
    DesignEdge,
    DesignRecord,
    EdgeReport,
    LoopTiming,
    MuComponents,
    NeighbourInput,
    ScalingSine,
    TruthFrame,
    TruthVehicle,
)

S = 1_000_000_000


# --- tables and reasons ----------------------------------------------------------------------


def test_format_table_aligns_columns_and_right_aligns_numbers() -> None:
    lines = format_table(("agent", "result", "ms"), [(1, "acked", 1.25), (12, "refused", None)])
    assert lines[0].split() == ["agent", "result", "ms"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    assert lines[2].split() == ["1", "acked", "1.2"] or lines[2].split() == ["1", "acked", "1.3"]
    assert lines[3].split() == ["12", "refused", "-"]
    # numbers right-aligned: the agent column ends at the same offset in every row
    assert lines[2].index("1 ") + 1 == lines[3].index("12") + 2


def test_upload_report_names_the_refusing_agent_and_its_reason() -> None:
    reason = "edge 4 (2->4) is not incident to agent 3"
    report = UploadReport(
        results=(
            UploadResult(1, "acked", round_trip_ms=1.8),
            UploadResult(3, "refused", reason, 2.1),
            UploadResult(2, "acked", round_trip_ms=1.5),
            UploadResult(4, "timeout", "agent 4: no reply within 2.0 s", attempts=3),
        )
    )
    assert not report.ok
    assert [r.agent_id for r in report.failed] == [3, 4]
    assert report.reason() == (
        f"agent 3 refused: {reason}; agent 4 did not answer: agent 4: no reply within 2.0 s"
    )
    table = report.table()
    assert table[0].split()[:2] == ["agent", "result"]
    assert [line.split()[0] for line in table[2:]] == ["1", "2", "3", "4"]
    assert reason in table[4]
    err = UploadFailed(report)
    assert str(err).startswith("agent 3 refused: edge 4 (2->4)")
    assert exit_code_of(err) == EXIT_AGENTS
    assert UploadReport(results=(UploadResult(1, "acked"),)).reason() == ""


def test_command_report_tables_and_failures() -> None:
    rows = (
        CommandResult(1, "acked", latency_ms=0.9, stamp_ns=10),
        CommandResult(2, "no ack"),
        CommandResult(3, "refused", "not ready (state configured)", 1.1, 12),
    )
    report = CommandReport("start", "start-abc", 0, 5 * S, rows)
    assert not report.ok
    assert report.last_ack_ns == 10
    assert report.reason() == (
        "agent 2 did not ack start; agent 3 refused start: not ready (state configured)"
    )
    assert report.table()[0].split() == ["agent", "start", "ack", "ms", "reason"]
    assert exit_code_of(CommandNotAcked(report)) == EXIT_NOT_ACKED
    assert not CommandReport("hold", "h", 0, None, ()).ok
    ok = CommandReport("hold", "h", 0, None, (CommandResult(1, "acked", stamp_ns=3),))
    assert ok.ok and ok.reason() == ""


def test_match_fleet_missing_block_extra_reported() -> None:
    m = match_fleet([1, 2, 3, 4], {"1", "3", "4", "7", "ground-x"})
    assert m.missing == (2,) and m.extra == (7,) and not m.ok
    assert m.notes("f")[0].startswith("note: agent 7 is alive in fleet 'f' but not in the scenario")
    assert match_fleet([1, 2], ["1", "2"]).ok
    assert str(AgentsMissing("x", [2])) == "agent 2 missing: no agent 2 in fleet 'x'"
    assert str(AgentsMissing("x", [4, 2])) == "agents 2, 4 missing: no agents 2, 4 in fleet 'x'"


@pytest.mark.parametrize(
    ("exc", "code"),
    [
        (ScenarioError("scenario.formation.edges: ..."), EXIT_USAGE),
        (RigidityError("not rigid"), EXIT_USAGE),
        (ScalingError("scaling.amplitude"), EXIT_USAGE),
        (DesignError("degenerate"), EXIT_USAGE),
        (AgentsMissing("x", [2]), EXIT_AGENTS),
        (NoAgents("x", 1.0), EXIT_AGENTS),
        (NoAgentError("no agent 2"), EXIT_AGENTS),
        (TransportError("session"), EXIT_FAILURE),
        (RuntimeError("bug"), EXIT_FAILURE),
    ],
)
def test_exit_codes(exc: BaseException, code: int) -> None:
    assert exit_code_of(exc) == code


# --- formation measurements ------------------------------------------------------------------


def _square(side: float = 15.0) -> np.ndarray:
    return np.array([[0, 0], [side, 0], [side, side], [0, side]], dtype=float)


@pytest.mark.parametrize("w", [0.0, 0.1333, -0.5])
def test_angular_velocity_2d_ignores_translation_and_scaling(w: float) -> None:
    p2 = _square() + [100.0, -40.0]
    r = p2 - p2.mean(axis=0)
    v2 = w * np.stack([-r[:, 1], r[:, 0]], axis=1) + 0.3 * r + [1.0, 2.0]
    p = np.hstack([p2, np.full((4, 1), -10.0)])
    v = np.hstack([v2, np.zeros((4, 1))])
    assert angular_velocity(p, v, 2) == pytest.approx(w, abs=1e-12)


def test_angular_velocity_3d_least_squares() -> None:
    p = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], dtype=float)
    w = np.array([0.1, -0.2, 0.3])
    r = p - p.mean(axis=0)
    v = np.cross(w, r) + 0.05 * r + [1, 1, 0]
    got = angular_velocity(p, v, 3)
    assert got == pytest.approx(tuple(w), abs=1e-9)
    assert angular_velocity(p[:1], v[:1], 3) is None
    assert angular_velocity(np.zeros((3, 3)), np.zeros((3, 3)), 2) is None


def test_geodetic_to_local_ned_flat_earth() -> None:
    lat0, lon0 = 52.0, 6.0
    dlat = 15.0 / ned_scales(lat0, 10.0)[0]  # WGS84 (swarm.geo), as the plant and the agents
    ned = geodetic_to_local_ned(
        np.array([lat0, lat0 + dlat, lat0]), np.array([lon0, lon0, lon0]), np.array([10, 10, 12])
    )
    assert ned[1] == pytest.approx([15.0, 0.0, 0.0], abs=1e-6)
    assert ned[2][2] == pytest.approx(-2.0)


# --- monitor snapshot and rendering ----------------------------------------------------------


def _record(fleet: str) -> DesignRecord:
    edges = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
    dist = [15.0, 15.0, 15.0 * math.sqrt(2), 15.0, 15.0]
    return DesignRecord(
        fleet=fleet,
        scenario="paper-square",
        stamp_ns=0,
        dims=2,
        positions=[[0, 0], [15, 0], [15, 15], [0, 15]],
        gain=5.0,
        velocity=[0.0, 0.0],
        angular_velocity=0.1333,
        scaling=ScalingSine(amplitude=0.26667, omega=1.5),
        edges=[
            DesignEdge(
                id=k + 1, tail=t, head=h, distance=d, mu=MuComponents(), mu_tilde=MuComponents()
            )
            for k, ((t, h), d) in enumerate(zip(edges, dist, strict=True))
        ],
    )


def _status(aid: int, state: str, now: int, t0: int | None = None, **kw) -> AgentStatus:
    return AgentStatus(
        agent_id=aid, stamp_ns=now - S // 10, state=state, mission_t0_ns=t0, loop_rate_hz=50.0,
        data_age_s=0.004, config_id=7, **kw,
    )


def _report(aid: int, now: int, edges: list[EdgeReport], **kw) -> ControlReport:
    return ControlReport(
        agent_id=aid,
        seq=1,
        stamp_ns=now,
        t_s=3.0,
        config_id=7,
        own_state=NeighbourInput(agent_id=aid, seq=1, stamp_ns=now),
        edges=edges,
        command_body_m_s=[0.0, 0.0, 0.0],
        timing=LoopTiming(period_s=0.02, jitter_s=0.0, compute_s=0.001, data_age_s=0.006),
        **kw,
    )


def _edge(k: int, nb: int, role: str, desired: float, measured: float) -> EdgeReport:
    return EdgeReport(
        edge=k, neighbour=nb, role=role, z_body_m=[1.0, 0.0, 0.0], measured_m=measured,
        desired_m=desired, error_m=measured - desired, mu=0.0,
    )


def test_build_snapshot_agents_edges_formation() -> None:
    fleet = new_fleet()
    now = 1_000 * S
    t0 = now - 3 * S
    statuses = {
        1: (_status(1, "running", now, t0), now),
        2: (_status(2, "holding", now, t0), now),
        3: (_status(3, "running", now, t0), now),
        4: (_status(4, "running", now, t0), now - 5 * S),
        7: (_status(7, "waiting_config", now), now),
    }
    controls = {
        1: (_report(1, now, [_edge(1, 2, "tail", 17.0, 17.1), _edge(3, 3, "head", 24.0, 24.05)]), now),
        2: (_report(2, now, [_edge(1, 1, "head", 17.0, 17.3)], holding=True,
                    hold_reason="neighbour 3 stale", stale_neighbours=[3]), now),
        # old report: ignored
        3: (_report(3, now, [_edge(2, 2, "tail", 17.0, 99.0)]), now - 10 * S),
    }
    # truth: the square rotating at 0.2 rad/s
    p = _square()
    r = p - p.mean(axis=0)
    v = 0.2 * np.stack([-r[:, 1], r[:, 0]], axis=1)
    truth = TruthFrame(
        stamp_ns=now, t=3.0,
        vehicles=[TruthVehicle(id=i + 1, position=[*p[i], -10.0], velocity=[*v[i], 0.0], yaw=0.0)
                  for i in range(4)],
    )
    snap = build_snapshot(
        fleet=fleet, now_ns=now, statuses=statuses, controls=controls, truth=truth,
        truth_recv_ns=now, alive={1, 2, 3, 7}, expected=(1, 2, 3, 4), record=_record(fleet),
        duration_s=20.0, rejoining={3}, events=["agent 4 lost (liveliness)"],
    )
    by_id = {a.agent_id: a for a in snap.agents}
    assert sorted(by_id) == [1, 2, 3, 4, 7]
    assert by_id[4].state == "lost" and not by_id[4].alive
    assert by_id[2].holding and by_id[2].stale_neighbours == (3,)
    assert "neighbour 3 stale" in by_id[2].note
    assert "rejoining" in by_id[3].note
    assert "not in scenario" in by_id[7].note
    assert by_id[1].data_age_ms == pytest.approx(6.0)
    assert snap.mission_t0_ns == t0 and snap.mission_time_s == pytest.approx(3.0)
    edges = {e.edge: e for e in snap.edges}
    assert sorted(edges) == [1, 2, 3, 4, 5]
    assert edges[1].error_m == pytest.approx(0.1)  # the tail's report wins
    assert (edges[3].tail, edges[3].head) == (3, 1) and edges[3].error_m == pytest.approx(0.05)
    assert edges[2].error_m is None  # only a stale report
    assert snap.max_abs_error_m == pytest.approx(0.1)
    assert snap.angular_velocity_source == "truth"
    assert snap.angular_velocity_rad_s == pytest.approx(0.2)
    assert snap.design_angular_velocity_rad_s == pytest.approx(0.1333)
    assert snap.scale == pytest.approx(np.mean([17.1 / 15.0, 24.05 / (15 * math.sqrt(2))]))
    assert snap.scale_desired == pytest.approx(np.mean([17.0 / 15.0, 24.0 / (15 * math.sqrt(2))]))

    lines = render_screen(snap, width=120)
    text = "\n".join(lines)
    assert lines[0].startswith(f"swarm-ground monitor  fleet {fleet}  scenario paper-square")
    assert "t =    3.0 s  [" in lines[1] and "17.0 s left" in lines[1]
    assert any(line.split()[:3] == ["agent", "state", "loop"] for line in lines)
    assert any(line.split()[:2] == ["edge", "tail->head"] for line in lines)
    assert "3->1" in text and "+0.1000" in text
    assert "formation: max |e| 0.100 m  w +0.200 rad/s (truth) design +0.133" in text
    assert "agent 4 lost (liveliness)" in text
    assert all(len(line) <= 120 for line in lines)
    line = summary_line(snap)
    assert line.startswith("t 3.0/20 s (17.0 s left) | agents: ")
    assert "1 holding" in line and "1 lost" in line and "max |e| 0.100 m" in line
    assert "\x1b" not in line


def test_snapshot_without_scenario_uses_states_and_ratio() -> None:
    now = 50 * S
    origin = Geodetic(52.0, 6.0, 10.0)  # WGS84 (swarm.geo), as the plant and the agents
    p = _square(10.0)
    r = p - p.mean(axis=0)
    v = -0.3 * np.stack([-r[:, 1], r[:, 0]], axis=1)
    points = ned_to_geodetic(origin, [[n, e, 0.0] for n, e in p])
    states = {
        i + 1: (
            AgentState(
                agent_id=i + 1, seq=1, stamp_ns=now, lat_deg=float(points.lat_deg[i]),
                lon_deg=float(points.lon_deg[i]),
                alt_m=10.0, velocity_ned_m_s=[*v[i], 0.0], yaw_rad=0.0,
            ),
            now,
        )
        for i in range(4)
    }
    controls = {1: (_report(1, now, [_edge(1, 2, "tail", 10.0, 10.5)]), now)}
    snap = build_snapshot(fleet="f", now_ns=now, states=states, controls=controls, alive={1, 2, 3, 4})
    assert snap.angular_velocity_source == "states"
    assert snap.angular_velocity_rad_s == pytest.approx(-0.3, rel=1e-3)
    assert snap.scale == pytest.approx(1.05) and snap.scale_desired is None
    assert snap.mission_t0_ns is None
    assert [a.state for a in snap.agents] == ["-", "-", "-", "-"]
    text = "\n".join(render_screen(snap))
    assert "mission not started" in text and "scale/desired 1.050" in text
    empty = build_snapshot(fleet="f", now_ns=now)
    assert "no agents in the fleet yet" in render_screen(empty)
    assert summary_line(empty).startswith("t - | agents: no agents")


def test_progress_bar() -> None:
    assert progress_bar(5.0, 20.0, width=20) == "[#####...............]  25%  15.0 s left"
    assert progress_bar(30.0, 20.0, width=4) == "[####] 100%  0.0 s left"
    assert progress_bar(-1.0, 20.0, width=4) == "[....]   0%  20.0 s left"


def test_screen_tty_redraws_in_place_and_plain_prints_lines() -> None:
    snap = build_snapshot(fleet="f", now_ns=S, statuses={1: (_status(1, "ready", S), S)}, alive={1})
    buf = io.StringIO()
    tty = Screen(buf, tty=True)
    tty.frame(snap, width=80)
    tty.frame(snap, width=80)
    tty.close()
    out = buf.getvalue()
    assert out.count(CLEAR_SCREEN) == 1 and out.count(HOME) == 2
    assert "agent" in out and "ready" in out
    buf = io.StringIO()
    plain = Screen(buf, tty=False)
    plain.line(snap)
    plain.event("agent 2 is back")
    assert "\x1b" not in buf.getvalue()
    assert buf.getvalue().splitlines() == [summary_line(snap), "event: agent 2 is back"]


# --- CLI usage -------------------------------------------------------------------------------


def test_cli_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["upload", "no/such/scenario.toml", "--fleet", "x"]) == EXIT_USAGE
    assert "scenario file 'no/such/scenario.toml' does not exist" in capsys.readouterr().err
    assert main(["hold", "--fleet", "bad/name"]) == EXIT_USAGE
    assert "fleet name 'bad/name' is invalid" in capsys.readouterr().err
    assert main(["stop", "--fleet", "x", "--timeout", "0"]) == EXIT_USAGE
    with pytest.raises(SystemExit) as exc:
        main(["run", "--fleet", "x"])  # SCENARIO is required for run
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["fly", "--fleet", "x"])
    assert exc.value.code == 2


def test_cli_help_documents_commands_and_exit_codes() -> None:
    text = build_parser().format_help()
    for word in ("upload", "start", "hold", "resume", "stop", "land", "monitor", "run"):
        assert word in text
    assert "exit codes:" in text and "3  refused or missing agents" in text
    sub = subprocess.run(
        [PY, "-m", "ground_station", "run", "--help"], cwd=REPO, capture_output=True, text=True,
        timeout=60,
    )
    assert sub.returncode == 0
    assert "--no-rejoin" in sub.stdout and "--retries" in sub.stdout and "--zenoh-mode" in sub.stdout


# --- real processes, no agents ---------------------------------------------------------------


def _read_pty(master: int, proc: subprocess.Popen, timeout_s: float) -> str:
    import os
    import select
    import time

    chunks = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 0.1)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed its side
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    return b"".join(chunks).decode(errors="replace")


def run_under_pty(argv: list[str], timeout_s: float = 30.0) -> tuple[int, str]:
    """Run argv with a pseudo-terminal as stdout/stderr (openpty + subprocess: no bare fork)."""
    import os

    master, slave = os.openpty()
    try:
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=REPO,
            start_new_session=True,
        )
        os.close(slave)
        slave = -1
        try:
            out = _read_pty(master, proc, timeout_s)
            code = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return code, out
    finally:
        os.close(master)
        if slave >= 0:
            os.close(slave)


def test_monitor_without_agents_tty_and_piped() -> None:
    fleet = new_fleet()
    argv = [PY, "-m", "ground_station", "monitor", "--fleet", fleet, "--duration", "1"]
    code, out = run_under_pty(argv)
    assert code == 0, out
    assert CLEAR_SCREEN in out and HOME in out
    assert f"swarm-ground monitor  fleet {fleet}" in out and "no agents in the fleet yet" in out
    piped = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert piped.returncode == 0, piped.stderr
    assert "\x1b" not in piped.stdout
    assert piped.stdout.splitlines()[0].startswith("t - | agents: no agents")


def test_command_without_agents_exits_3() -> None:
    fleet = new_fleet()
    sub = subprocess.run(
        [PY, "-m", "ground_station", "hold", "--fleet", fleet, "--wait-agents", "0.5"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert sub.returncode == EXIT_AGENTS
    assert sub.stderr.strip() == f"swarm-ground: no agent alive in fleet {fleet!r} (waited 0.5 s)"


# --- scenario validation: refused before anything is sent ------------------------------------

_SQUARE = (REPO / "scenarios" / "paper_square.toml").read_text()


def test_bundled_scenario_prepares_design_and_shares() -> None:
    from ground_station.mission import prepare_mission

    mission = prepare_mission(REPO / "scenarios" / "paper_square.toml", "f")
    assert mission.agent_ids == (1, 2, 3, 4) and mission.record.scenario == "paper-square"
    assert mission.record.fleet == "f" and mission.record.stamp_ns > 0
    assert [e.edge for e in mission.configs[3].edges] == [2, 3, 4]
    assert {c.config_id for c in mission.configs.values()} == {mission.config_id}


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("gain = 5.0", "gain = 5.0\ngian = 1.0"), "formation.gian: unknown key"),
        (("amplitude = 0.26667", "amplitude = 1.5"), "scaling signal makes distances non-positive"),
        (
            ("[15.0, 15.0], [0.0, 15.0]]", "[30.0, 0.0], [0.0, 15.0]]"),
            "agent 2: its 2 incident directions are collinear",
        ),
    ],
)
def test_bad_scenarios_exit_2_naming_the_problem(
    tmp_path, capsys: pytest.CaptureFixture[str], edit: tuple[str, str], message: str
) -> None:
    old, new = edit
    assert old in _SQUARE
    path = tmp_path / "s.toml"
    path.write_text(_SQUARE.replace(old, new))
    # A fleet nobody serves: the scenario is refused before any session is opened.
    assert main(["upload", str(path), "--fleet", new_fleet(), "--wait-agents", "0.1"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("swarm-ground: ") and message in err and err.count("\n") == 1


def test_non_rigid_scenario_exit_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "ring.toml"
    path.write_text(
        'name = "ring"\nduration_s = 5.0\n[formation]\n'
        "positions = [[0, 0], [15, 0], [15, 15], [0, 15]]\nedges = [[1, 2], [2, 3], [3, 4], [4, 1]]\n"
        "gain = 1.0\n"
    )
    assert main(["run", str(path), "--fleet", new_fleet()]) == EXIT_USAGE
    assert "not infinitesimally rigid" in capsys.readouterr().err


# --- rejoin decisions (ground_station.rejoin.Rejoiner) on a scripted station ------------------


class _Watcher:
    def __init__(self) -> None:
        self.pending: list[tuple[str, bool, int]] = []
        self.ids: set[str] = set()

    def events(self) -> list[tuple[str, bool, int]]:
        out, self.pending = self.pending, []
        return out

    def alive(self) -> set[str]:
        return set(self.ids)


class _Station:
    """What Rejoiner uses of GroundStation; records the uploads and commands it sends."""

    def __init__(self) -> None:
        from swarm.clock import WallClock

        self.clock = WallClock()
        self.agents = _Watcher()
        self.latest: dict[int, tuple[AgentStatus, int]] = {}
        self.sent: list[tuple[str, int | None]] = []  # (kind, t0) and ("upload", config id)
        self.refuse: dict[str, str] = {}

    def set(self, aid: int, state: str, **kw) -> None:
        import time

        now = time.time_ns()
        self.latest[aid] = (AgentStatus(agent_id=aid, stamp_ns=now, state=state, **kw), now)  # type: ignore[arg-type]

    def statuses(self) -> dict[int, tuple[AgentStatus, int]]:
        return self.latest

    def alive_agents(self) -> set[int]:
        return {int(i) for i in self.agents.ids}

    def upload(self, configs) -> UploadReport:
        import time

        rows = []
        for aid, cfg in configs.items():
            self.sent.append(("upload", cfg.config_id))
            rows.append(UploadResult(aid, "acked", round_trip_ms=1.0, config_id=cfg.config_id))
            time.sleep(0.001)
        return UploadReport(results=tuple(rows))

    def command(self, kind: str, targets, *, t0_ns: int | None = None) -> CommandReport:
        import time

        self.sent.append((kind, t0_ns))
        now = time.time_ns()
        rows = tuple(
            CommandResult(aid, "refused", self.refuse[kind], 1.0, now) if kind in self.refuse
            else CommandResult(aid, "acked", "", 1.0, now)
            for aid in targets
        )
        time.sleep(0.002)  # statuses set after this are stamped after the ack
        return CommandReport(kind, f"{kind}-x", now, t0_ns, rows)


def _rejoiner(**kw):
    import time

    from ground_station.mission import prepare_mission
    from ground_station.rejoin import Rejoiner

    mission = prepare_mission(REPO / "scenarios" / "paper_square.toml", "f")
    st = _Station()
    st.agents.ids = {"1", "2", "3", "4"}
    rj = Rejoiner(st, mission.configs, **kw)  # type: ignore[arg-type]
    rj.stage, rj.t0_ns = "started", time.time_ns() - 10 * S
    for aid in mission.agent_ids:
        rj.acked_ns[aid] = time.time_ns() - 20 * S
    return rj, st, mission.config_id


def _until(rj, pred, timeout_s: float = 3.0) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, rj.events
        rj.step()
        time.sleep(0.01)


def test_rejoiner_brings_back_an_agent_in_error_mid_mission() -> None:
    import time

    rj, st, cid = _rejoiner(error_grace_s=0.3)
    t0 = rj.t0_ns
    # In error but it knows the mission (t0 and config): it gets the grace to recover itself.
    st.set(2, "error", last_error="vehicle 2 left OFFBOARD (now AUTO.LOITER)", config_id=cid,
           mission_t0_ns=t0)
    rj.step()
    assert st.sent == [] and not rj.busy()
    time.sleep(0.35)
    st.set(2, "error", last_error="vehicle 2 left OFFBOARD (now AUTO.LOITER)", config_id=cid,
           mission_t0_ns=t0)
    rj.step()
    # It has the configuration: no upload, a takeoff, then the start once it is airborne.
    assert st.sent == [("takeoff", None)] and rj.busy() == {2}
    assert "agent 2 in error mid-mission (vehicle 2 left OFFBOARD" in rj.events[-1]
    st.set(2, "ready", config_id=cid, mission_t0_ns=t0)
    rj.step()
    assert st.sent[-1] == ("start", t0) and not rj.busy()
    assert rj.events[-1].startswith("agent 2 rejoined the mission (same t0) in ")
    # Recovered by itself within the grace: nothing is sent.
    st.sent.clear()
    st.set(3, "error", config_id=cid, mission_t0_ns=t0)
    rj.step()
    st.set(3, "arming", config_id=cid, mission_t0_ns=t0)
    time.sleep(0.35)
    rj.step()
    assert st.sent == [] and not rj.busy()


def test_rejoiner_error_without_the_mission_reconfigures_at_once_not_when_dead() -> None:
    rj, st, cid = _rejoiner(error_grace_s=60)
    st.agents.ids.discard("4")
    st.set(4, "error", last_error="x")  # not alive: liveliness will tell when it is back
    st.set(1, "error", last_error="vehicle 1: no heartbeat for 3.1 s", config_id=cid - 1)
    rj.step()
    assert st.sent == [("upload", cid), ("takeoff", None)] and rj.busy() == {1}
    # A takeoff it refuses fails the task (retried later), unless it is back in the mission.
    rj2, st2, cid2 = _rejoiner(error_grace_s=0)
    st2.refuse["takeoff"] = "takeoff: already flying the mission (state running)"
    st2.set(1, "error", config_id=cid2, mission_t0_ns=rj2.t0_ns)
    real_command = st2.command

    def command(kind, targets, **kw):
        report = real_command(kind, targets, **kw)
        st2.set(1, "running", config_id=cid2, mission_t0_ns=rj2.t0_ns)  # recovered meanwhile
        return report

    st2.command = command  # type: ignore[method-assign]
    rj2.step()
    assert st2.sent == [("takeoff", None)] and not rj2.busy()
    assert "agent 1 rejoined the mission (same t0): already running" in rj2.events[-1]


def test_rejoiner_comeback_waits_for_a_fresh_status() -> None:
    import time

    rj, st, cid = _rejoiner(settle_s=0.3)
    t0 = rj.t0_ns
    # A hang past the lease: the token goes and comes back; the agent still runs the mission.
    st.set(3, "running", config_id=cid, mission_t0_ns=t0)  # from before the comeback
    now = time.time_ns()
    st.agents.pending = [("3", False, now), ("3", True, now + 1000)]
    rj.step()
    assert rj.busy() == {3} and st.sent == []
    assert rj.events[-2:] == ["agent 3 lost (liveliness)", "agent 3 is back (liveliness): checking its status"]
    time.sleep(0.1)
    st.set(3, "holding", config_id=cid, mission_t0_ns=t0)
    _until(rj, lambda: not rj.busy())
    assert st.sent == []  # no takeoff: a running agent refuses it
    assert rj.events[-1].startswith("agent 3 rejoined the mission (same t0): already holding after 0.")
    # A restart: waits for a configuration -> upload, takeoff, start with the mission t0.
    st.set(3, "running", config_id=cid, mission_t0_ns=t0)  # (a holding fleet: hold it too)
    st.agents.pending = [("2", True, time.time_ns())]
    rj.step()
    assert st.sent == []
    st.set(2, "waiting_config")
    rj.step()  # a new process: no need to let it settle
    assert st.sent == [("upload", cid), ("takeoff", None)]
    st.set(2, "taking_off", config_id=cid)
    rj.step()
    assert st.sent[-1] == ("takeoff", None) and rj.busy() == {2}
    st.set(2, "ready", config_id=cid)
    rj.step()
    assert st.sent[-1] == ("start", t0) and not rj.busy()
    # No fresh status at all within the settle time: upload and take off as before.
    st.sent.clear()
    st.agents.pending = [("4", True, time.time_ns() + S)]  # every status predates it
    _until(rj, lambda: st.sent)
    assert st.sent == [("upload", cid), ("takeoff", None)]


# --- upload: an agent's queryable discovered late, or never ----------------------------------

_SERVE_ONE = """
import sys, time
from swarm.net import transport
from swarm.messages import AgentConfig, ConfigAck, decode
fleet, aid = sys.argv[1], int(sys.argv[2])
with transport.open_session() as s:
    def ack(payload):
        cfg = decode(payload, AgentConfig)
        return ConfigAck(agent_id=aid, config_id=cfg.config_id, ok=True)
    q = transport.serve_config(s, fleet, aid, ack)
    print("serving", flush=True)
    sys.stdin.read()
"""


@pytest.mark.slow
def test_upload_waits_for_a_late_queryable_then_names_a_missing_agent() -> None:
    import time

    from ground_station.mission import prepare_mission
    from ground_station.station import GroundStation

    fleet = new_fleet("up")
    mission = prepare_mission(REPO / "scenarios" / "paper_square.toml", fleet)
    with GroundStation.open(fleet, timeout_s=8.0) as station:
        # The agent's process starts now: its session and queryable take a while to appear.
        proc = subprocess.Popen([PY, "-c", _SERVE_ONE, fleet, "1"], cwd=REPO, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        try:
            started = time.monotonic()
            report = station.upload({1: mission.configs[1]})
            took = time.monotonic() - started
            row = report.results[0]
            print(f"late queryable: {row.result} after {took:.2f} s, {row.attempts} tries")
            assert row.ok and row.attempts > 1, row
            assert proc.stdout is not None and proc.stdout.readline().strip() == "serving"
        finally:
            proc.communicate("", timeout=20)
        # Nobody serves agent 3: missing after the timeout, the reason names the agent.
        started = time.monotonic()
        report = station.upload({3: mission.configs[3]}, timeout_s=1.0)
        took = time.monotonic() - started
        row = report.results[0]
        print(f"missing agent: {row.sentence()} ({took:.2f} s)")
        assert row.result == "missing" and row.attempts > 3
        assert 1.0 <= took < 3.0
        assert row.sentence().startswith(f"agent 3 missing: no agent 3 in fleet {fleet!r}")
        assert "still nothing after" in row.reason and "over 1.0 s" in row.reason


@pytest.mark.parametrize("commanded", [False, True])
def test_a_rejoining_agent_is_held_only_when_the_fleet_is_held_by_command(commanded: bool) -> None:
    """Neighbours hold while the agent is gone (stale neighbour): a rejoin must not read that as
    a fleet hold, or it holds the agent for good and the formation never reconverges (seen in
    the netns partition test). Only a commanded hold (AgentStatus.commanded_hold) is copied."""
    import time

    rj, st, cid = _rejoiner()
    t0 = rj.t0_ns
    for aid in (1, 3, 4):
        st.set(aid, "holding", config_id=cid, mission_t0_ns=t0, commanded_hold=commanded,
               stale_neighbours=[] if commanded else [2])
    st.agents.pending = [("2", True, time.time_ns())]
    rj.step()
    st.set(2, "waiting_config")
    rj.step()
    st.set(2, "ready", config_id=cid)
    _until(rj, lambda: not rj.busy())
    assert ("start", t0) in st.sent
    assert (("hold", None) in st.sent) is commanded, st.sent
