"""Replay onto Zenoh (to a subscriber in another process) and the re-simulation check.

The subscriber is this file run as a script: `python tests/test_replay.py subscribe FLEET OUT`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from support import PY, REPO, new_fleet, wait_for  # noqa: E402
from test_recorder import recorded_run  # noqa: E402

from swarm.messages import AgentState, ControlReport, decode, encode  # noqa: E402
from swarm.net import keys  # noqa: E402
from swarm.recording.mcap_io import RunWriter, iter_records, message_type_for_key, rewrite_fleet  # noqa: E402
from swarm.recording.replay import verify  # noqa: E402

THIS = str(Path(__file__).resolve())
SWARM = [PY, "-m", "swarm"]


def subscribe_main(argv: list[str]) -> int:
    """Record (key, sha1 of payload) of every sample on swarm/<fleet>/** until SIGTERM."""
    from swarm.net import transport

    parser = argparse.ArgumentParser()
    parser.add_argument("fleet")
    parser.add_argument("out")
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    got: list[tuple[str, str]] = []
    with transport.open_session() as session:
        sub = session.declare_subscriber(
            keys.fleet_all(args.fleet),
            lambda s: got.append((str(s.key_expr), hashlib.sha1(s.payload.to_bytes()).hexdigest())),
        )
        print("ready", flush=True)
        last = -1
        while not stop.wait(0.2):
            if len(got) != last:
                last = len(got)
                print(f"received {last}", flush=True)
        sub.undeclare()
    Path(args.out).write_text("\n".join(json.dumps(g) for g in got))
    return 0


@pytest.fixture(scope="module")
def recording():
    return recorded_run()


@pytest.mark.slow
def test_replay_at_10x_delivers_every_sample_in_order(recording, procs, tmp_path):
    new = new_fleet("replay")
    out = tmp_path / "received.jsonl"
    sub = procs.start("sub", [PY, THIS, "subscribe", new, str(out)])
    wait_for(lambda: "ready" in procs.log("sub"), 30, "subscriber ready")
    expected = [
        (rewrite_fleet(rec.topic, new), hashlib.sha1(rec.data).hexdigest())
        for rec in iter_records(recording.path)
        if "/viz/" not in rec.topic
    ]
    result = subprocess.run(
        SWARM + ["replay", str(recording.path), "--speed", "10", "--fleet", new],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    assert f"replayed {len(expected)} messages" in result.stdout
    assert "replay: 100%" in result.stderr  # plain progress lines when not a TTY
    wait_for(
        lambda: f"received {len(expected)}" in procs.log("sub"), 20, "every replayed sample"
    )
    procs.stop(sub)
    got = [tuple(json.loads(line)) for line in out.read_text().splitlines()]
    assert len(got) == len(expected)
    # per key, exactly the recorded sequence; overall, the recording order
    for key in {k for k, _ in expected}:
        assert [g for g in got if g[0] == key] == [e for e in expected if e[0] == key], key
    assert got == expected


@pytest.mark.slow
def test_replay_topic_filter_and_viz_default(recording, tmp_path):
    """In-process: only the selected topics are republished; viz/ only on request."""
    from swarm.net import transport
    from swarm.recording.replay import Progress, replay

    new = new_fleet("rf")
    got: list[str] = []
    with transport.open_session() as pub_s, transport.open_session() as sub_s:
        sub = sub_s.declare_subscriber(keys.fleet_all(new), lambda s: got.append(str(s.key_expr)))
        quiet = Progress(1, stream=open(tmp_path / "progress.txt", "w"))
        res = replay(
            pub_s,
            recording.path,
            speed=50,
            fleet=new,
            topics=["swarm/*/agent/2/**", "swarm/*/viz/**"],
            progress=quiet,
        )
        wait_for(lambda: len(got) >= res.published, 10, "replayed samples")
        sub.undeclare()
    assert res.matched and res.published == len(got)
    assert {k.split("/")[-1] for k in got} == {"state", "control", "status", "active"}
    assert all(k.startswith(f"swarm/{new}/agent/2/") for k in got)


@pytest.mark.slow
def test_verify_passes_on_a_clean_log(recording):
    result = subprocess.run(
        SWARM + ["replay", str(recording.path), "--verify"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "verify: PASS" in result.stdout
    for ident in range(1, 5):
        assert f"agent {ident}: " in result.stdout


def _copy_with(src: Path, dst: Path, change) -> None:
    """Rewrite src into dst through change(topic, data) -> bytes | None (None drops it)."""
    with RunWriter(dst) as w:
        for rec in iter_records(src):
            data = change(rec.topic, rec.data)
            if data is not None:
                w.write(rec.topic, data, rec.log_time_ns, rec.publish_time_ns)


@pytest.mark.slow
def test_verify_fails_when_one_command_was_altered(recording, tmp_path):
    altered = tmp_path / "altered.mcap"
    done = []

    def change(topic: str, data: bytes) -> bytes:
        if done or message_type_for_key(topic) is not ControlReport:
            return data
        report = decode(data, ControlReport)
        if report.agent_id != 3 or report.t_s is None or report.t_s < 1.0:
            return data
        report.command_body_m_s[1] += 1e-6
        done.append(report.seq)
        return encode(report)

    _copy_with(recording.path, altered, change)
    assert done
    result = verify(altered, 1e-9)
    assert not result.ok
    assert not verify(altered, 1e-9, max_missing_ratio=1.0).ok  # missing inputs are not the issue
    bad = result.agents[3]
    assert bad.mismatches == 1 and bad.max_diff_m_s == pytest.approx(1e-6, rel=1e-3)
    assert f"tick seq {done[0]}" in bad.first_mismatch
    assert all(result.agents[i].ok() for i in (1, 2, 4))
    # the CLI says so and exits non-zero
    proc = subprocess.run(
        SWARM + ["replay", str(altered), "--verify"], capture_output=True, text=True, cwd=REPO
    )
    assert proc.returncode == 1 and "verify: FAIL" in proc.stdout
    # a looser tolerance accepts it
    assert verify(altered, 1e-5).ok


@pytest.mark.slow
def test_verify_names_missing_inputs(recording, tmp_path):
    holed = tmp_path / "holed.mcap"
    dropped = []

    def change(topic: str, data: bytes) -> bytes | None:
        if message_type_for_key(topic) is AgentState and not dropped and "/agent/2/" in topic:
            state = decode(data, AgentState)
            if state.seq == 60:
                dropped.append(state.seq)
                return None
        if topic.endswith("/agent/4/config/active"):
            return None
        return data

    _copy_with(recording.path, holed, change)
    result = verify(holed)
    assert not result.ok
    assert any("state seq 60 of agent 2" in m for m in result.agents[1].missing)
    assert any("configuration 7 of agent 4 is not recorded" in m for m in result.agents[4].missing)
    assert result.agents[1].unverifiable >= 1 and result.agents[4].unverifiable > 100
    text = result.text()
    assert "missing: " in text and "verify: FAIL" in text
    # agent 1 lost one tick of ~110: accepted with a 5 % allowance; agent 4 lost all of them
    loose = verify(holed, max_missing_ratio=0.05)
    assert loose.agents[1].ok(0.05) and not loose.agents[4].ok(0.05) and not loose.ok


@pytest.mark.slow
def test_verify_names_hostile_recorded_payloads_and_goes_on(recording, tmp_path):
    """The real recording with garbage added the way a recorder keeps it (raw, on the real
    keys): nesting 100k deep, also inside a field the partial state decoder skips. Every tick
    is still re-simulated exactly; the garbage is named, not raised."""
    deep = b"[" * 100_000 + b"]" * 100_000
    f = recording.fleet
    state_key, control_key = keys.agent_state(f, 2), keys.agent_control(f, 1)
    hostile = {
        state_key: b'{"seq": 1, "stamp_ns": 2, "x": ' + deep + b"}",
        control_key: deep,
        keys.agent_config_active(f, 3): deep,
        keys.agent_status(f, 4): deep,
        keys.fleet_cmd(f): b'{"a":' * 100_000 + b"1" + b"}" * 100_000,
    }
    path = tmp_path / "hostile.mcap"
    pending = dict(hostile)
    with RunWriter(path) as w:
        for rec in iter_records(recording.path):
            w.write(rec.topic, rec.data, rec.log_time_ns, rec.publish_time_ns)
            if rec.topic in pending:  # right after the first real one on the key
                w.write(rec.topic, pending.pop(rec.topic), rec.log_time_ns, rec.publish_time_ns)
    assert not pending
    clean = verify(recording.path)
    result = verify(path)
    assert set(result.agents) == set(clean.agents) == {1, 2, 3, 4}
    for i, verdict in result.agents.items():
        assert verdict.mismatches == 0 and verdict.ticks == clean.agents[i].ticks > 0, i
        assert f"undecodable state on {state_key}" in verdict.missing, i
    assert result.agents[1].unverifiable == 1
    assert any(m.startswith(f"undecodable control report on {control_key}")
               for m in result.agents[1].missing)
    assert not result.ok and "verify: FAIL" in result.text()  # garbage inputs are named


def test_verify_without_control_reports_fails_clearly(tmp_path):
    path = tmp_path / "empty.mcap"
    with RunWriter(path) as w:
        w.write("swarm/f/plant/truth", b'{"stamp_ns": 1, "t": null, "vehicles": []}', 1)
    result = verify(path)
    assert not result.ok and "no control reports" in result.text()


def _square_configs(fleet: str):
    """The paper's square with zero motion parameters: the agents only converge to the shape."""
    import math

    from swarm.messages import AgentConfig, ConfigEdge, MuComponents

    square = [(0.0, 0.0), (15.0, 0.0), (15.0, 15.0), (0.0, 15.0)]
    edges = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
    configs = {
        i: AgentConfig(
            fleet=fleet,
            agent_id=i,
            config_id=1,
            dims=2,
            gain=1.5,
            altitude_m=3.0,
            edges=[
                ConfigEdge(
                    edge=k,
                    tail=a,
                    head=b,
                    d_star_m=math.dist(square[a - 1], square[b - 1]),
                    mu=MuComponents(),
                )
                for k, (a, b) in enumerate(edges, start=1)
                if i in (a, b)
            ],
        )
        for i in range(1, 5)
    }
    return square, edges, configs


@pytest.mark.slow
def test_record_and_verify_a_real_4_agent_run(procs, tmp_path):
    """SITL plant + 4 agent processes (tests/harness.py), recorded by a `swarm record` process:
    the recording re-simulates exactly and reports the loop of all four agents."""
    if not (REPO / "agent_proc" / "__main__.py").exists() or not (REPO / "sitl_plant" / "__main__.py").exists():
        pytest.skip("the agent and plant processes are not there yet")
    from harness import FleetHarness
    from test_recorder import start_recorder

    from swarm.messages import DesignEdge, DesignRecord, MuComponents, ScalingNone
    from swarm.recording.report import build_report

    fleet = new_fleet("real")
    square, edges, configs = _square_configs(fleet)
    out = tmp_path / "run.mcap"
    rec = start_recorder(procs, "recorder", fleet, out)
    with FleetHarness(procs, scenario=None, configs=configs, fleet=fleet) as run:
        design_pub = run.session.declare_publisher(keys.ground_design(fleet))
        # a put before the recorder's subscription is known to this new session goes nowhere
        wait_for(lambda: design_pub.matching_status.matching, 20, "the recorder's subscription")
        design_pub.put(encode(
            DesignRecord(
                fleet=fleet,
                scenario="real-square",
                stamp_ns=time.time_ns(),
                dims=2,
                positions=[list(p) for p in square],
                gain=1.5,
                velocity=[0.0, 0.0],
                angular_velocity=0.0,
                scaling=ScalingNone(),
                edges=[
                    DesignEdge(
                        id=k,
                        tail=a,
                        head=b,
                        distance=_dist(square, a, b),
                        mu=MuComponents(),
                        mu_tilde=MuComponents(),
                    )
                    for k, (a, b) in enumerate(edges, start=1)
                ],
            )
        ))
        run.start_plant()
        run.start_agents()
        run.wait_state("waiting_config")
        run.upload()
        run.takeoff()
        run.start()
        run.wait_mission_time(4.0)
    rec.signal(signal.SIGINT)
    assert rec.wait(30) == 0, procs.log("recorder")
    # Live states and reports are best effort: on a loaded 2-core box a few may not reach the
    # recorder (it counts them as gaps). Every tick that was recorded whole must reproduce.
    result = verify(out, max_missing_ratio=0.05)
    assert result.ok, result.text()
    for v in result.agents.values():
        assert v.mismatches == 0 and v.max_diff_m_s <= 1e-9 and v.ticks >= 100, result.text()
    rep = build_report(out)
    assert rep["agents"] == 4 and rep["loop"]["agents_reporting"] == 4
    assert 40 < rep["loop"]["rate_hz_median"] < 60
    assert rep["formation"]["steady_state_max_abs_error_m"] is not None


def _dist(points, a: int, b: int) -> float:
    import math

    return math.dist(points[a - 1], points[b - 1])


def _tool_main(argv: list[str]) -> int:
    if argv and argv[0] == "subscribe":
        return subscribe_main(argv[1:])
    print(f"unknown tool {argv[:1]}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_tool_main(sys.argv[1:]))

