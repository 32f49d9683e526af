"""The recorder as a real process, fed by real Zenoh publishers in another process.

The publisher is this file run as a script (`python tests/test_recorder.py fleet ...`): a small
4-agent fleet in one process that publishes what the real one does (design, active configs,
start command, statuses, stamped states, control reports computed with swarm.formation.control's pure
step, truth), so the recording can be checked end to end, re-simulated (--verify) and replayed.
"""

from __future__ import annotations

import argparse
import atexit
import functools
import json
import math
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from support import PY, REPO, Procs, new_fleet, wait_for  # noqa: E402

from swarm.messages import AgentConfig, ControlReport, DesignRecord, NeighbourInput, decode  # noqa: E402
from swarm.net import keys  # noqa: E402
from swarm.recording.mcap_io import iter_records, message_type_for_key, read_metadata, summarize  # noqa: E402

THIS = str(Path(__file__).resolve())
SWARM = [PY, "-m", "swarm"]
SQUARE = [[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]]
EDGES = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
SCENARIO_TOML = 'name = "recorder-test"\nduration_s = 3.0\n'


# --- the publisher process ------------------------------------------------------------------


def fleet_main(argv: list[str]) -> int:
    """A 4-agent fleet in one process: publishes until --duration, then prints its counts."""
    import numpy as np

    from swarm import geo
    from swarm.formation import control
    from swarm.messages import (
        AgentState,
        AgentStatus,
        ConfigEdge,
        DesignEdge,
        FleetCommand,
        LoopTiming,
        MuComponents,
        ScalingSine,
        TruthFrame,
        TruthVehicle,
    )
    from swarm.net import transport

    parser = argparse.ArgumentParser()
    parser.add_argument("fleet")
    parser.add_argument("--duration", type=float, default=2.5)
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--start-after", type=float, default=0.3)
    parser.add_argument("--wait-recorder", type=float, default=30.0)
    args = parser.parse_args(argv)
    fleet = args.fleet
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    spec = ScalingSine(amplitude=0.1, omega=1.5)
    p_star = np.array(SQUARE)
    d_star = {(a, b): float(np.linalg.norm(p_star[a - 1] - p_star[b - 1])) for a, b in EDGES}
    mu = {k: MuComponents(rotation=0.3 * (-1) ** k, scaling=1.0) for k in range(1, 6)}
    design = DesignRecord(
        fleet=fleet,
        scenario="recorder-test",
        stamp_ns=time.time_ns(),
        dims=2,
        positions=SQUARE,
        gain=2.0,
        velocity=[0.0, 0.0],
        angular_velocity=0.1,
        scaling=spec,
        edges=[
            DesignEdge(id=k, tail=a, head=b, distance=d_star[(a, b)], mu=mu[k], mu_tilde=mu[k])
            for k, (a, b) in enumerate(EDGES, start=1)
        ],
    )
    configs = {
        i: AgentConfig(
            fleet=fleet,
            agent_id=i,
            config_id=7,
            dims=2,
            gain=2.0,
            scaling=spec,
            edges=[
                ConfigEdge(edge=k, tail=a, head=b, d_star_m=d_star[(a, b)], mu=mu[k])
                for k, (a, b) in enumerate(EDGES, start=1)
                if i in (a, b)
            ],
        )
        for i in range(1, 5)
    }
    rng = np.random.default_rng(1)
    pos = {i: np.array([*p_star[i - 1], -10.0]) + np.r_[rng.uniform(-2, 2, 2), 0.0] for i in configs}
    yaw = {i: float(rng.uniform(-math.pi, math.pi)) for i in configs}
    home = geo.Geodetic(52.0, 6.0, 0.0)
    counts: dict[str, int] = {}

    with transport.open_session() as session:
        watcher = transport.LivelinessWatcher(session, fleet, "recorder")
        deadline = time.monotonic() + args.wait_recorder
        while not watcher.alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        if not watcher.alive():
            print("no recorder", flush=True)
            return 2
        time.sleep(0.3)  # the recorder's subscription reaches this session with its token
        pubs: dict[str, transport._Publisher] = {}

        def put(key: str, msg) -> None:
            # Reliable even for states: four agents in one session publish their states in a
            # burst, and a best-effort burst may be dropped at the sender's queue (the recorder
            # counts such a loss as a gap, but these tests want a complete recording).
            if key not in pubs:
                pubs[key] = transport.BlockingPublisher(session, key)
            pubs[key].put(msg)
            counts[key] = counts.get(key, 0) + 1

        put(keys.ground_design(fleet), design)
        for i, cfg in configs.items():
            put(keys.agent_config_active(fleet, i), cfg)
        t0_ns = time.time_ns() + int(args.start_after * 1e9)
        put(keys.fleet_cmd(fleet), FleetCommand(cmd_id="c1", kind="start", issued_ns=time.time_ns(), t0_ns=t0_ns))
        print("publishing", flush=True)
        period_s = 1.0 / args.rate
        seq = 0
        start = time.monotonic()
        next_tick = start
        last_ns: int | None = None
        while not stop and time.monotonic() - start < args.duration:
            now_ns = time.time_ns()
            states = {}
            for i in configs:
                g = geo.ned_to_geodetic(home, pos[i])
                st = AgentState(
                    agent_id=i,
                    seq=seq,
                    stamp_ns=now_ns,
                    lat_deg=float(g.lat_deg),
                    lon_deg=float(g.lon_deg),
                    alt_m=float(g.alt_m),
                    velocity_ned_m_s=[0.0, 0.0, 0.0],
                    yaw_rad=yaw[i],
                    position_local_ned_m=[float(x) for x in pos[i]],
                )
                states[i] = st
                put(keys.agent_state(fleet, i), st)
            control_ns = now_ns + 1_000_000
            running = control_ns >= t0_ns
            for i, cfg in configs.items():
                own = states[i]
                if running:
                    out = control.compute_command(cfg, own, states, control_ns, t0_ns)
                    command = out.command_body_m_s
                else:
                    out = None
                    command = control.takeoff_command(cfg, own, control_ns)
                report = ControlReport(
                    agent_id=i,
                    seq=seq,
                    stamp_ns=control_ns,
                    t_s=out.t_s if out else None,
                    config_id=cfg.config_id,
                    own_state=out.own_input if out else NeighbourInput(agent_id=i, seq=own.seq, stamp_ns=own.stamp_ns),
                    neighbours=out.neighbour_inputs if out else [],
                    edges=out.edges if out else [],
                    command_body_m_s=[float(x) for x in command],
                    holding=out.holding if out else True,
                    hold_reason=out.hold_reason if out else "before start",
                    stale_neighbours=out.stale_neighbours if out else [],
                    timing=LoopTiming(
                        period_s=(now_ns - last_ns) / 1e9 if last_ns else period_s,
                        jitter_s=0.0,
                        compute_s=(time.time_ns() - now_ns) / 1e9,
                        data_age_s=out.data_age_s if out else 0.0,
                    ),
                )
                put(keys.agent_control(fleet, i), report)
                v_ned = control.ned_from_body(np.asarray(command), yaw[i])
                pos[i] = pos[i] + v_ned * period_s
            if seq % 10 == 0:
                for i in configs:
                    put(
                        keys.agent_status(fleet, i),
                        AgentStatus(
                            agent_id=i,
                            stamp_ns=now_ns,
                            state="running" if running else "ready",
                            config_id=7,
                            mission_t0_ns=t0_ns,
                        ),
                    )
            put(
                keys.plant_truth(fleet),
                TruthFrame(
                    stamp_ns=now_ns,
                    t=(now_ns - t0_ns) / 1e9 if running else None,
                    vehicles=[
                        TruthVehicle(id=i, position=[float(x) for x in pos[i]], velocity=[0.0, 0.0, 0.0], yaw=yaw[i])
                        for i in configs
                    ],
                ),
            )
            if seq % 25 == 0:
                print(f"tick {seq}", flush=True)
            last_ns = now_ns
            seq += 1
            next_tick += period_s
            time.sleep(max(0.0, next_tick - time.monotonic()))
        time.sleep(0.3)  # let the last reliable samples leave before the session closes
        for pub in pubs.values():
            pub.close()
    print("COUNTS " + json.dumps(counts), flush=True)
    return 0


# --- fixtures --------------------------------------------------------------------------------


@dataclass
class Recording:
    path: Path
    fleet: str
    published: dict[str, int]
    recorder_log: str
    recorder_rc: int


def _counts(log: str) -> dict[str, int]:
    for line in log.splitlines():
        if line.startswith("COUNTS "):
            return json.loads(line[len("COUNTS ") :])
    raise AssertionError(f"publisher printed no counts:\n{log}")


def start_recorder(procs: Procs, name: str, fleet: str, out: Path, *extra: str):
    proc = procs.start(name, SWARM + ["record", "--fleet", fleet, "--out", str(out), *extra])
    wait_for(lambda: "recording " in procs.log(name) or proc.poll() is not None, 30, f"{name} up")
    assert proc.poll() is None, procs.log(name)
    return proc


@functools.cache
def recorded_run() -> Recording:
    """One real recording (recorder process <- fleet process), shared by the test modules."""
    root = Path(tempfile.mkdtemp(prefix="rec_"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    procs = Procs(root)
    fleet = new_fleet("rec")
    scenario = root / "scenario.toml"
    scenario.write_text(SCENARIO_TOML)
    try:
        rec = start_recorder(procs, "recorder", fleet, root / "run.mcap", "--scenario", str(scenario))
        pub = procs.start("fleet", [PY, THIS, "fleet", fleet, "--duration", "2.5"])
        pub.wait(60)
        assert pub.returncode == 0, procs.log("fleet")
        rec.signal(signal.SIGINT)
        rec.wait(30)
        return Recording(
            path=root / "run.mcap",
            fleet=fleet,
            published=_counts(procs.log("fleet")),
            recorder_log=procs.log("recorder"),
            recorder_rc=rec.returncode,
        )
    finally:
        procs.close()


@pytest.fixture(scope="module")
def recording() -> Recording:
    return recorded_run()


# --- tests -----------------------------------------------------------------------------------


@pytest.mark.slow
def test_recorder_records_every_published_sample(recording):
    assert recording.recorder_rc == 0, recording.recorder_log
    info = summarize(recording.path)
    assert info.state.complete and not info.state.truncated
    for topic, count in recording.published.items():
        assert info.channels[topic].count == count, topic
    assert "0 missing by sequence number" in recording.recorder_log
    summary = json.loads(read_metadata(recording.path)["recorder_summary"]["json"])
    assert summary["gaps"] == 0 and summary["messages"] == info.messages


@pytest.mark.slow
def test_every_channel_has_a_schema_and_every_payload_decodes(recording):
    info = summarize(recording.path)
    assert len(info.channels) == 4 * 4 + 5  # state, control, status, config per agent + 5
    for topic, ch in info.channels.items():
        if "/viz/" in topic:  # the foxglove-sdk's typed messages
            assert ch.schema_encoding == ch.message_encoding == "protobuf", topic
            continue
        assert ch.schema_encoding == "jsonschema" and ch.message_encoding == "json", topic
        assert json.loads(ch.schema_data), topic
        kind = message_type_for_key(topic)
        if kind is not None:
            assert ch.schema_name == f"swarm.{kind.__name__}"
    decoded = 0
    for rec in iter_records(recording.path):
        kind = message_type_for_key(rec.topic)
        if kind is not None:
            decode(rec.data, kind)
            decoded += 1
        else:
            assert rec.topic.startswith(keys.fleet_root(recording.fleet) + "/viz/"), rec.topic
    assert decoded == sum(recording.published.values())


@pytest.mark.slow
def test_publish_time_is_the_message_stamp_and_log_time_the_receive(recording):
    n = 0
    for rec in iter_records(recording.path, [keys.all_agent_states(recording.fleet)]):
        stamp = json.loads(rec.data)["stamp_ns"]
        assert rec.publish_time_ns == stamp
        assert 0 <= rec.log_time_ns - stamp < 5e9
        n += 1
    assert n > 0
    cmd = next(iter_records(recording.path, [keys.fleet_cmd(recording.fleet)]))
    assert cmd.publish_time_ns == json.loads(cmd.data)["issued_ns"]


@pytest.mark.slow
def test_metadata_holds_scenario_and_design(recording):
    meta = read_metadata(recording.path)
    assert meta["scenario"]["toml"] == SCENARIO_TOML
    design = decode(meta["design"]["json"], DesignRecord)
    assert design.fleet == recording.fleet and len(design.edges) == 5
    assert meta["recorder"]["fleet"] == recording.fleet


@pytest.mark.slow
def test_foxglove_channels_decode_with_the_sdk_schemas(recording):
    from foxglove_client import decode_protobuf

    info = summarize(recording.path)
    scene, poses = keys.viz_scene(recording.fleet), keys.viz_poses(recording.fleet)
    assert info.channels[scene].schema_name == "foxglove.SceneUpdate"
    assert info.channels[poses].schema_name == "foxglove.PosesInFrame"
    assert info.channels[scene].count >= 10
    n = 0
    for rec in iter_records(recording.path, [scene, poses]):
        ch = info.channels[rec.topic]
        msg = decode_protobuf(ch.schema_name, ch.schema_data, rec.data)
        if rec.topic == scene:
            ids = [e["id"] for e in msg["entities"]]
            assert sum(i.startswith("vehicle/") for i in ids) == 4
            assert sum(i.startswith("edge/") for i in ids) == 5
        else:
            assert len(msg["poses"]) == 4
        n += 1
    assert n == info.channels[scene].count + info.channels[poses].count


@pytest.mark.slow
def test_sigkill_mid_run_then_recover_loses_at_most_about_a_second(tmp_path, procs, fleet):
    out = tmp_path / "run.mcap"
    rec = start_recorder(procs, "recorder", fleet, out)
    pub = procs.start("fleet", [PY, THIS, "fleet", fleet, "--duration", "6"])
    wait_for(lambda: "tick 125" in procs.log("fleet"), 30, "2.5 s of publishing")
    rec.signal(signal.SIGKILL)
    killed_ns = time.time_ns()
    rec.wait(10)
    procs.stop(pub)
    info = summarize(out)
    assert info.state.truncated and not info.state.complete
    result = subprocess.run(
        SWARM + ["recover", str(out), "-o", str(tmp_path / "fixed.mcap")],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    assert "recovered" in result.stdout and "input truncated" in result.stdout

    from mcap.reader import make_reader

    with open(tmp_path / "fixed.mcap", "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics  # the seeking reader accepts it: a valid file
        n = sum(1 for _ in reader.iter_messages())
    assert n == stats.message_count > 0
    assert (killed_ns - stats.message_end_time) / 1e9 < 1.5
    # the design and every channel's schema survived
    fixed = summarize(tmp_path / "fixed.mcap")
    assert "design" in fixed.metadata
    assert all(ch.schema_name for ch in fixed.channels.values())

    # a restarted recorder with the same --out does not clobber the first file
    size = out.stat().st_size
    rec2 = start_recorder(procs, "recorder2", fleet, out)
    assert f"-> {tmp_path / 'run.1.mcap'}" in procs.log("recorder2")
    rec2.signal(signal.SIGTERM)
    assert rec2.wait(30) == 0
    assert out.stat().st_size == size
    assert summarize(tmp_path / "run.1.mcap").state.complete


def test_next_free_path(tmp_path):
    from swarm.recording.recorder import next_free_path

    p = tmp_path / "run.mcap"
    assert next_free_path(p) == p
    p.write_bytes(b"x")
    assert next_free_path(p) == tmp_path / "run.1.mcap"
    (tmp_path / "run.1.mcap").write_bytes(b"x")
    assert next_free_path(p) == tmp_path / "run.2.mcap"


@pytest.mark.parametrize("handler", ["callback", "fifo"])
def test_recorder_in_process_keeps_bad_payloads_as_they_came(tmp_path, fleet, handler):
    """A Recorder on an in-process session, fed by another session: the library API."""
    from swarm.messages import TruthFrame, TruthVehicle, encode
    from swarm.net import transport
    from swarm.recording.recorder import Recorder

    with transport.open_session() as rec_s, transport.open_session() as pub_s:
        with Recorder(rec_s, fleet, tmp_path / "r.mcap", viz_rate_hz=0, handler=handler) as recorder:
            pub = pub_s.declare_publisher(keys.plant_truth(fleet))
            wait_for(lambda: pub.matching_status.matching, 10, "the recorder's subscription")
            for k in range(5):
                frame = TruthFrame(stamp_ns=k, t=None, vehicles=[TruthVehicle(id=1, position=[0, 0, 0], velocity=[0, 0, 0], yaw=0)])
                pub.put(encode(frame))
            pub_s.put(keys.agent_state(fleet, 1), b"not json")
            wait_for(lambda: recorder.summary().messages == 6, 10, "six samples")
            pub.undeclare()
        summary = recorder.summary()
    assert summary.topics[keys.agent_state(fleet, 1)]["undecodable"] == 1
    info = summarize(tmp_path / "r.mcap")
    assert info.messages == 6 and keys.viz_scene(fleet) not in info.channels  # viz disabled
    bad = next(iter_records(tmp_path / "r.mcap", [keys.agent_state(fleet, 1)]))
    assert bad.data == b"not json"  # recorded as it crossed the wire


DEPTH = 100_000  # far beyond the interpreter's recursion limit (1000)


def nested(depth: int = DEPTH, opener: bytes = b"[", closer: bytes = b"]") -> bytes:
    return opener * depth + b"1" + closer * depth


@pytest.mark.slow
def test_recorder_process_survives_hostile_payloads_and_records_them_raw(tmp_path, procs, fleet):
    """Real Zenoh puts of garbage a partial decode cannot survive (nesting 100k deep inside a
    field it skips, stamps outside MCAP's range, non-UTF-8 and non-DesignRecord designs, a
    well-typed truth frame the Foxglove extras cannot draw) into a real `swarm record`: every
    payload is recorded as it came, each bad one counted once, and the recorder exits 0."""
    import zenoh

    from swarm.messages import (
        AgentState,
        AgentStatus,
        DesignEdge,
        MuComponents,
        ScalingNone,
        TruthFrame,
        TruthVehicle,
        encode,
    )
    from swarm.net import transport

    design = DesignRecord(
        fleet=fleet, scenario="hostile", stamp_ns=1, dims=2, positions=[[0.0, 0.0], [15.0, 0.0]],
        gain=1.0, velocity=[0.0, 0.0], angular_velocity=0.0, scaling=ScalingNone(),
        edges=[DesignEdge(id=1, tail=1, head=2, distance=15.0, mu=MuComponents(),
                          mu_tilde=MuComponents())],
    )
    state = AgentState(agent_id=1, seq=1, stamp_ns=10**18, lat_deg=52.0, lon_deg=6.0, alt_m=10.0,
                       velocity_ned_m_s=[0.0, 0.0, 0.0], yaw_rad=0.0)
    clean = encode(state)
    status = encode(AgentStatus(agent_id=1, stamp_ns=77, state="running"))
    # Well-typed, but vehicle 2's position has 2 components: its edge cannot be drawn.
    odd_truth = encode(TruthFrame(stamp_ns=5, t=0.0, vehicles=[
        TruthVehicle(id=1, position=[0.0, 0.0, -10.0], velocity=[0.0, 0.0, 0.0], yaw=0.0),
        TruthVehicle(id=2, position=[15.0, 0.0], velocity=[0.0, 0.0, 0.0], yaw=0.0)]))
    f = fleet
    junk_key = f"{keys.fleet_root(f)}/junk"
    # (key, payload, counted as undecodable), in publishing order
    sent = [
        (keys.ground_design(f), encode(design), False),
        (keys.agent_state(f, 1), clean[:-1] + b',"x":' + nested() + b"}", True),
        (keys.fleet_cmd(f), nested(opener=b'{"a":', closer=b"}"), True),
        (keys.ground_design(f), nested(), True),
        (keys.ground_design(f), b'\xff\xfe{"v": 1}', True),  # not UTF-8
        (keys.ground_design(f), b'{"v": 1, "stamp_ns": 3}', True),  # JSON, not a DesignRecord
        (keys.plant_truth(f), b'{"stamp_ns": 4, "vehicles": ' + nested() + b"}", True),
        (keys.plant_truth(f), odd_truth, False),
        (keys.agent_status(f, 1), status.replace(b'"stamp_ns":77', b'"stamp_ns":-5'), True),
        (keys.agent_control(f, 1), b'{"stamp_ns": %d, "seq": 1}' % (2**64 + 1), True),
        (junk_key, nested(), True),
        (keys.agent_state(f, 1), clean, False),  # the writer is still alive after all that
    ]
    assert b'"stamp_ns":-5' in sent[8][1]
    out = tmp_path / "run.mcap"
    rec = start_recorder(procs, "recorder", fleet, out, "--chunk-flush", "0.2")
    with transport.open_session() as session:
        pubs = {
            key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                           reliability=zenoh.Reliability.RELIABLE)
            for key in dict.fromkeys(k for k, _, _ in sent)
        }
        for pub in pubs.values():
            wait_for(lambda pub=pub: pub.matching_status.matching, 20, "the recorder's subscription")
        for key, payload, _ in sent:
            pubs[key].put(payload)

        def last_recorded() -> bool:
            recs = list(iter_records(out, [keys.agent_state(f, 1)]))
            return len(recs) == 2 and recs[-1].data == clean

        wait_for(last_recorded, 30, "the clean state after the garbage in the file")
        for pub in pubs.values():
            pub.undeclare()
    assert rec.poll() is None, procs.log("recorder")
    rec.signal(signal.SIGINT)
    assert rec.wait(30) == 0, procs.log("recorder")
    log = procs.log("recorder")

    info = summarize(out)
    assert info.state.complete and not info.state.truncated
    by_topic: dict[str, list[bytes]] = {}
    for r in iter_records(out, lambda t: "/viz/" not in t):
        by_topic.setdefault(r.topic, []).append(r.data)
        if r.topic == keys.agent_status(f, 1):
            assert r.publish_time_ns == r.log_time_ns  # the unusable stamp: the receive time
    expected: dict[str, list[bytes]] = {}
    for key, payload, _ in sent:
        expected.setdefault(key, []).append(payload)
    assert by_topic == expected  # every payload, byte for byte, in order

    summary = json.loads(read_metadata(out)["recorder_summary"]["json"])
    bad = {k: v["undecodable"] for k, v in summary["topics"].items()}
    want: dict[str, int] = {}
    for key, _, counted in sent:
        want[key] = want.get(key, 0) + int(counted)
    assert bad == want
    assert summary["viz_skipped"] == 1 and summary["error"] == ""
    assert "1 truth frames could not be drawn" in log
    # The design metadata is the one DesignRecord; the garbage after it did not replace it.
    assert decode(read_metadata(out)["design"]["json"], DesignRecord) == design


def _tool_main(argv: list[str]) -> int:
    if argv and argv[0] == "fleet":
        return fleet_main(argv[1:])
    print(f"unknown tool {argv[:1]}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_tool_main(sys.argv[1:]))

