"""Report metrics on synthetic `swarm sim`-style recordings (exact motions written with
RunWriter: truth + design, no control), on control reports with known timing, and on a real
recording; the plot and the CLI."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from swarm.commands.plot import main as plot_main  # noqa: E402
from swarm.commands.report import main as report_main  # noqa: E402
from swarm.formation import scaling  # noqa: E402
from swarm.messages import (  # noqa: E402
    ControlReport,
    DesignEdge,
    DesignRecord,
    LoopTiming,
    MuComponents,
    NeighbourInput,
    ScalingNone,
    ScalingSine,
    TruthFrame,
    TruthVehicle,
    encode,
)
from swarm.net import keys  # noqa: E402
from swarm.recording.mcap_io import RunWriter  # noqa: E402
from swarm.recording.plot import plot_run  # noqa: E402
from swarm.recording.report import build_report, format_report  # noqa: E402
from swarm.recording.rundata import load_design  # noqa: E402

FLEET = "synth"
SQUARE = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
SQUARE_EDGES = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
T0_NS = 1_700_000_000_000_000_000


def _design(positions, edges, *, w=0.0, v=(0.0, 0.0), spec=None, compensated=True, dims=2):
    zero = MuComponents()
    p = np.asarray(positions, dtype=float)
    return DesignRecord(
        fleet=FLEET,
        scenario="synthetic",
        stamp_ns=T0_NS,
        dims=dims,
        positions=p.tolist(),
        gain=5.0,
        velocity=list(v),
        angular_velocity=w,
        scaling=spec or ScalingNone(),
        scale_compensated_rotation=compensated,
        edges=[
            DesignEdge(
                id=k, tail=a, head=b, distance=float(np.linalg.norm(p[a - 1] - p[b - 1])), mu=zero, mu_tilde=zero
            )
            for k, (a, b) in enumerate(edges, start=1)
        ],
    )


def _write(path, design: DesignRecord, positions_at, *, duration_s=20.0, rate_hz=50, pre_start=3, design_on="channel", extra=None):
    """Truth frames p(t) (n, 3) NED at rate_hz, with a few frames before the start (t null);
    extra(writer) writes more before the file is closed."""
    n = len(design.positions)
    with RunWriter(path) as w:
        if design_on == "channel":
            w.write(keys.ground_design(FLEET), design, T0_NS - 2 * 10**9)
        elif design_on == "metadata":
            w.metadata("design", {"json": encode(design).decode()})
        for k in range(-pre_start, int(duration_s * rate_hz) + 1):
            t = k / rate_hz
            p = positions_at(max(t, 0.0))
            stamp = T0_NS + round(t * 1e9)
            frame = TruthFrame(
                stamp_ns=stamp,
                t=t if k >= 0 else None,
                vehicles=[
                    TruthVehicle(id=i + 1, position=[float(x) for x in p[i]], velocity=[0.0] * 3, yaw=0.0)
                    for i in range(n)
                ],
            )
            w.write(keys.plant_truth(FLEET), frame, stamp)
        if extra is not None:
            extra(w)


def _rot2(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _square_motion(design: DesignRecord, w: float, v=(0.0, 0.0)):
    centre = SQUARE.mean(axis=0)
    r = SQUARE - centre

    def at(t: float) -> np.ndarray:
        scale = float(scaling.scale_of_t(design.scaling, t))
        ne = centre + np.asarray(v) * t + scale * r @ _rot2(w * t).T
        return np.column_stack([ne, np.full(len(ne), -10.0)])

    return at


def test_exact_rotating_scaling_square_gives_zero_error_and_the_design_rate(tmp_path):
    w = 1 / 7.5  # the paper's square spins at 1/7.5 rad/s
    spec = ScalingSine(amplitude=0.26667, omega=1.5)
    design = _design(SQUARE, SQUARE_EDGES, w=w, spec=spec)
    path = tmp_path / "run.mcap"
    _write(path, design, _square_motion(design, w))
    rep = build_report(path)
    f = rep["formation"]
    assert rep["scenario"] == "synthetic" and rep["agents"] == 4 and rep["dims"] == 2
    assert rep["duration_s"] == pytest.approx(20.0)
    assert rep["truth_frames"] == 1001
    assert f["steady_state_max_abs_error_m"] < 1e-12 and f["rms_error_m"] < 1e-12
    assert f["settling_time_s"] == 0.0 and f["steady_state_from_s"] == pytest.approx(10.0)
    av = f["angular_velocity_rad_s"]
    assert av["design"] == w
    assert av["measured"] == pytest.approx(w, abs=1e-12)
    assert av["expected_mean"] == pytest.approx(w, abs=1e-12)
    assert f["scale"]["steady_state_max_abs_error"] < 1e-12
    assert f["scale"]["design_min"] == pytest.approx(1 - 0.26667, abs=1e-4)
    assert f["centroid_velocity"]["measured_speed_m_s"] < 1e-9
    assert rep["loop"]["rate_hz_min"] is None and rep["loop"]["latency_ms"]["p50"] is None
    assert rep["messages"][keys.plant_truth(FLEET)] == {"count": 1004, "gaps": 0, "reordered": 0, "undecodable": 0}
    json.dumps(rep, allow_nan=False)
    assert "angular velocity" in format_report(rep)


def test_clockwise_rotation_is_negative_and_uncompensated_rate_is_expected_to_vary(tmp_path):
    spec = ScalingSine(amplitude=0.2, omega=1.0)
    design = _design(SQUARE, SQUARE_EDGES, w=-0.2, spec=spec, compensated=False)
    path = tmp_path / "run.mcap"
    _write(path, design, _square_motion(design, -0.2))
    av = build_report(path)["formation"]["angular_velocity_rad_s"]
    assert av["measured"] == pytest.approx(-0.2, abs=1e-12)
    # constant mu_omega would turn at w / (1 + s(t)): the expected mean differs from w
    t = np.arange(500, 1001) / 50.0
    mid = (scaling.scale_of_t(spec, t[1:]) + scaling.scale_of_t(spec, t[:-1])) / 2
    assert av["expected_mean"] == pytest.approx(float(np.mean(-0.2 / mid)), rel=1e-9)


def test_translating_square_measures_the_centroid_velocity(tmp_path):
    design = _design(SQUARE, SQUARE_EDGES, v=(1.0, -2.0))
    path = tmp_path / "run.mcap"
    _write(path, design, _square_motion(design, 0.0, v=(1.0, -2.0)), duration_s=5.0)
    f = build_report(path)["formation"]
    assert f["centroid_velocity"]["design_speed_m_s"] == pytest.approx(math.sqrt(5))
    assert f["centroid_velocity"]["measured_speed_m_s"] == pytest.approx(math.sqrt(5), abs=1e-9)
    assert f["centroid_velocity"]["measured_mean_velocity_ned_m_s"] == pytest.approx([1.0, -2.0, 0.0], abs=1e-9)
    assert f["angular_velocity_rad_s"]["measured"] == pytest.approx(0.0, abs=1e-12)


def test_tetrahedron_rotating_in_3d(tmp_path):
    tet = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [5.0, 8.66, 0.0], [5.0, 2.89, 8.16]])
    edges = [(1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (3, 4)]
    w_vec = np.array([0.1, -0.2, 0.3])
    design = _design(tet, edges, w=w_vec.tolist(), v=(0.0, 0.0, 0.0), dims=3)
    centre = tet.mean(axis=0)
    axis = w_vec / np.linalg.norm(w_vec)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])

    def at(t: float) -> np.ndarray:
        a = np.linalg.norm(w_vec) * t
        r = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
        return centre + (tet - centre) @ r.T

    path = tmp_path / "tet.mcap"
    _write(path, design, at, duration_s=6.0)
    f = build_report(path)["formation"]
    assert f["steady_state_max_abs_error_m"] < 1e-12
    assert f["angular_velocity_rad_s"]["measured"] == pytest.approx(np.linalg.norm(w_vec), abs=1e-9)


def test_error_and_settling_time_of_a_decaying_offset(tmp_path):
    design = _design(SQUARE, SQUARE_EDGES)

    def at(t: float) -> np.ndarray:
        p = np.column_stack([SQUARE, np.full(4, -10.0)])
        p[1, 0] += 3.0 * math.exp(-t)  # agent 2 pushed north: edge 1-2 is 3 e^-t m too long
        return p

    path = tmp_path / "run.mcap"
    _write(path, design, at, duration_s=10.0)
    f = build_report(path)["formation"]
    assert f["initial_max_abs_error_m"] == pytest.approx(3.0)
    assert f["steady_state_max_abs_error_m"] == pytest.approx(3.0 * math.exp(-5.0))
    assert f["per_edge_steady_state_max_abs_error_m"]["1:1-2"] == pytest.approx(3.0 * math.exp(-5.0))
    # threshold 2 % of the shortest d* (0.3 m): 3 e^-t < 0.3 from t = ln 10 = 2.3026 s -> 2.32 s
    assert f["settling_threshold_m"] == pytest.approx(0.3)
    assert f["settling_time_s"] == pytest.approx(2.32)
    assert build_report(path, settle_tol_m=1e-9)["formation"]["settling_time_s"] is None


def test_the_mission_is_from_t0_to_the_stop_command(tmp_path):
    from swarm.messages import FleetCommand

    design = _design(SQUARE, SQUARE_EDGES)
    path = tmp_path / "run.mcap"
    with RunWriter(path) as w:
        w.write(keys.ground_design(FLEET), design, T0_NS - 2 * 10**9)
        w.write(keys.fleet_cmd(FLEET), FleetCommand(cmd_id="a", kind="start", issued_ns=T0_NS - 10**9, t0_ns=T0_NS), T0_NS - 10**9)
        for k in range(-50, 501):  # the plant may stamp t < 0 before the start
            t = k / 50
            stamp = T0_NS + round(t * 1e9)
            if k == 250:
                w.write(keys.fleet_cmd(FLEET), FleetCommand(cmd_id="b", kind="stop", issued_ns=stamp), stamp)
            p = np.column_stack([SQUARE, np.full(4, -10.0)])
            p[1, 0] += 1.0 if t > 5.0 else 0.0  # after the stop: not the mission any more
            frame = TruthFrame(
                stamp_ns=stamp,
                t=t,
                vehicles=[TruthVehicle(id=i + 1, position=[float(x) for x in p[i]], velocity=[0.0] * 3, yaw=0.0) for i in range(4)],
            )
            w.write(keys.plant_truth(FLEET), frame, stamp)
    rep = build_report(path)
    assert rep["truth_frames"] == 251 and rep["duration_s"] == pytest.approx(5.0)
    assert rep["t0_ns"] == T0_NS
    assert rep["formation"]["steady_state_max_abs_error_m"] < 1e-12
    assert any("after the stop" in w for w in rep["warnings"])


def test_design_from_metadata_and_missing_design(tmp_path):
    design = _design(SQUARE, SQUARE_EDGES)
    path = tmp_path / "meta.mcap"
    _write(path, design, _square_motion(design, 0.0), duration_s=1.0, design_on="metadata")
    assert load_design(path) == design
    assert build_report(path)["formation"]["steady_state_max_abs_error_m"] < 1e-12
    bare = tmp_path / "bare.mcap"
    _write(bare, design, _square_motion(design, 0.0), duration_s=1.0, design_on=None)
    rep = build_report(bare)
    assert rep["formation"]["steady_state_max_abs_error_m"] is None
    assert rep["formation"]["angular_velocity_rad_s"]["measured"] is None
    assert any("no design" in w for w in rep["warnings"])
    assert "scale" not in format_report(rep)
    given = build_report(bare, scenario=design)  # the design given by the caller
    assert given["formation"]["steady_state_max_abs_error_m"] < 1e-12
    scenario_file = Path(__file__).resolve().parents[1] / "scenarios" / "paper_square.toml"
    if scenario_file.exists():  # the formation core designs it when the recording has none
        from swarm.formation.scenario import load_scenario

        scn = load_scenario(scenario_file)
        rep = build_report(bare, scenario=scn)
        assert rep["scenario"] == scn.name and rep["formation"]["rms_error_m"] is not None
        assert any("using the scenario's" in w for w in rep["warnings"])


def test_hostile_recorded_payloads_are_counted_undecodable_and_the_report_goes_on(tmp_path):
    """Garbage as a recorder keeps it (raw bytes on the real keys) in a real MCAP file: nesting
    100k deep (inside fields the partial decoders skip, too), integers beyond int64, non-UTF-8.
    The report counts each one and measures the formation as if they were not there."""
    design = _design(SQUARE, SQUARE_EDGES)
    deep = b"[" * 100_000 + b"]" * 100_000
    stamp = T0_NS + 10**9
    hostile = {
        keys.agent_state(FLEET, 1): [b'{"seq": 1, "x": ' + deep + b"}", deep],
        keys.agent_control(FLEET, 1): [
            b'{"agent_id": 1, "seq": 1, "stamp_ns": %d, "x": %s}' % (stamp, deep),
            b'{"agent_id": 1, "seq": %d, "stamp_ns": %d, "t_s": 1.0}' % (2**63, stamp),
            b'{"agent_id": 1, "seq": 2, "stamp_ns": %d, "t_s": 1.0}' % (2**64 + 1),
        ],
        keys.plant_truth(FLEET): [deep],
        keys.ground_design(FLEET): [deep, b'\xff{"v": 1}'],
        keys.fleet_cmd(FLEET): [b'{"a":' * 100_000 + b"1" + b"}" * 100_000],
        keys.agent_status(FLEET, 1): [deep],
    }

    def garbage(w: RunWriter) -> None:
        for key, payloads in hostile.items():
            for payload in payloads:
                w.write(key, payload, stamp)

    path = tmp_path / "hostile.mcap"
    _write(path, design, _square_motion(design, 0.0), duration_s=2.0, extra=garbage)
    rep = build_report(path)
    for key, payloads in hostile.items():
        assert rep["messages"][key]["undecodable"] == len(payloads), key
    assert rep["messages_total"]["undecodable"] == sum(len(p) for p in hostile.values())
    assert rep["formation"]["steady_state_max_abs_error_m"] < 1e-12  # the real design and truth
    assert rep["loop"]["agents_reporting"] == 0  # no control report decoded
    assert f"{sum(len(p) for p in hostile.values())} undecodable" in format_report(rep)


def test_loop_metrics_from_control_reports(tmp_path):
    path = tmp_path / "loop.mcap"
    with RunWriter(path) as w:
        for agent in (1, 2):
            for seq in range(101):
                stamp = T0_NS + seq * 20_000_000
                if agent == 2 and seq == 50:
                    continue  # one report lost: a gap
                report = ControlReport(
                    agent_id=agent,
                    seq=seq,
                    stamp_ns=stamp,
                    t_s=seq * 0.02,
                    config_id=1,
                    own_state=NeighbourInput(agent_id=agent, seq=seq, stamp_ns=stamp - 1_000_000),
                    neighbours=[NeighbourInput(agent_id=3 - agent, seq=seq, stamp_ns=stamp - 4_000_000)],
                    command_body_m_s=[0.0, 0.0, 0.0],
                    timing=LoopTiming(
                        period_s=0.02, jitter_s=0.0, compute_s=0.0005, data_age_s=0.004, deadline_missed=seq % 10 == 0
                    ),
                )
                w.write(keys.agent_control(FLEET, agent), report, stamp + 2_000_000, stamp)
    rep = build_report(path)
    loop = rep["loop"]
    assert loop["agents_reporting"] == 2
    assert loop["rate_hz_min"] == pytest.approx(50.0) and loop["rate_hz_median"] == pytest.approx(50.0)
    assert loop["deadline_miss_ratio"] == pytest.approx(21 / 201)  # every 10th tick; agent 2 lost one of them
    assert loop["latency_ms"]["p50"] == pytest.approx(4.0) and loop["latency_ms"]["source"] == "neighbour_stamp_to_control"
    assert loop["data_age_ms"]["p99"] == pytest.approx(4.0)
    assert loop["compute_ms"]["p50"] == pytest.approx(0.5)
    assert rep["messages"][keys.agent_control(FLEET, 2)]["gaps"] == 1
    assert rep["messages_total"]["gaps"] == 1
    assert rep["formation"]["rms_error_m"] is None


def test_cli_report_and_plot(tmp_path, capsys):
    spec = ScalingSine(amplitude=0.26667, omega=1.5)
    design = _design(SQUARE, SQUARE_EDGES, w=1 / 7.5, spec=spec)
    path = tmp_path / "run.mcap"
    _write(path, design, _square_motion(design, 1 / 7.5), duration_s=4.0)
    assert report_main([str(path), "--json", "-o", str(tmp_path / "report.json")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads((tmp_path / "report.json").read_text())
    for key in ("scenario", "agents", "duration_s", "formation", "loop", "messages"):
        assert key in printed
    assert report_main([str(path)]) == 0
    assert "steady-state max |e|" in capsys.readouterr().out
    assert plot_main([str(path), "-o", str(tmp_path / "f.png")]) == 0
    png = (tmp_path / "f.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.slow
def test_report_and_plot_of_a_real_recording(tmp_path):
    from test_recorder import recorded_run

    recording = recorded_run()
    rep = build_report(recording.path)
    assert rep["agents"] == 4 and rep["scenario"] == "recorder-test"
    assert rep["loop"]["agents_reporting"] == 4
    assert 40 < rep["loop"]["rate_hz_median"] < 60
    assert rep["loop"]["latency_ms"]["p99"] is not None
    assert rep["loop"]["state_wire_latency_ms"]["p50"] >= 0
    assert rep["messages_total"]["gaps"] == 0 and rep["messages_total"]["undecodable"] == 0
    assert rep["recorder"]["gaps"] == 0
    assert rep["formation"]["steady_state_max_abs_error_m"] >= 0
    json.dumps(rep, allow_nan=False)
    plot_run(recording.path, tmp_path / "formation.png")
    assert (tmp_path / "formation.png").stat().st_size > 20_000


def test_a_pause_that_began_in_a_machine_stall_counts_as_the_stall():
    """A freeze of the whole machine makes every agent see its neighbours stale: the fleet
    pauses (swarm/formation/pause.py) and resumes. That pause is the machine's, like the
    freeze: left out of the "outside the stalls" figure until PAUSE_SETTLE_S after its resume
    (the raw maximum keeps it). A pause that began elsewhere (an agent failed) stays in."""
    from swarm.recording.pause_report import PAUSE_SETTLE_S, stall_caused_pauses
    from swarm.recording.report import STALL_SETTLE_S

    stalls = [(10.0, 10.9, 0.6)]  # a 0.6 s freeze at 10 s, settled at 10.9 s
    pauses = [
        {"start_s": 10.59, "end_s": 12.1},  # began in the freeze
        {"start_s": 10.0 - STALL_SETTLE_S - 0.01, "end_s": 9.9},  # before it: an agent's own
        {"start_s": 15.0, "end_s": 16.0},  # long after it
        {"start_s": 10.2, "end_s": None},  # began in it and never resumed: to the end
    ]
    got = stall_caused_pauses(stalls, pauses, 20.0, STALL_SETTLE_S)
    assert got == [(10.59, 12.1 + PAUSE_SETTLE_S, 0.0), (10.2, 20.0, 0.0)]
