"""The live view (issue 18): a real WebSocket client (`websockets`, the Foxglove protocol) against
the foxglove-sdk server of `swarm view`, `swarm run --view` and `swarm replay --view`."""

from __future__ import annotations

import itertools
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from foxglove_client import SUBPROTOCOLS, decode_message, watch
from support import REPO, free_port_base, new_fleet

from swarm.messages import AgentState, TruthFrame, TruthVehicle, encode
from swarm.net import keys
from swarm.recording.live import LiveFeed, LiveServer, log_formats, stream_log
from swarm.recording.mcap_io import fleet_of_topic, iter_records, message_type_for_key

PY = sys.executable
OLD = Path(__file__).parent / "data" / "old_run.mcap"


def _design_payload(fleet: str) -> bytes:
    rec = next(iter_records(OLD, lambda t: t.endswith("/ground/design")))
    return rec.data.replace(
        f'"fleet":"{fleet_of_topic(rec.topic)}"'.encode(), f'"fleet":"{fleet}"'.encode()
    )


def test_a_late_viewer_gets_the_design_and_the_latest_state_at_once():
    fleet = "late"
    with LiveServer(port=0) as server:
        feed = LiveFeed(server, fleet)
        feed.feed(keys.ground_design(fleet), _design_payload(fleet), 1_000)
        for seq in range(5):
            state = AgentState(
                agent_id=1,
                seq=seq,
                stamp_ns=2_000 + seq,
                lat_deg=52.0,
                lon_deg=6.0,
                alt_m=10.0,
                yaw_rad=0.0,
                velocity_ned_m_s=[0.0, 0.0, 0.0],
            )
            feed.feed(keys.agent_state(fleet, 1), encode(state), 2_000 + seq)
        truth = TruthFrame(
            stamp_ns=3_000,
            t=0.5,
            vehicles=[
                TruthVehicle(
                    id=i,
                    position=[15.0 * (i in (2, 3)), 15.0 * (i in (3, 4)), -10.0],
                    velocity=[0.0, 0.0, 0.0],
                    yaw=0.0,
                )
                for i in range(1, 5)
            ],
        )
        feed.feed(keys.plant_truth(fleet), encode(truth), 3_000)
        session = watch(server.url, 5.0, until=lambda s: len(s.messages) >= 5)
    assert session.subprotocol in SUBPROTOCOLS
    got = {session.channels[m.channel_id]["topic"]: m for m in session.messages}
    design = decode_message(
        session.channels[got[keys.ground_design(fleet)].channel_id],
        got[keys.ground_design(fleet)].data,
    )
    assert design["fleet"] == fleet and len(design["edges"]) == 5
    state = got[keys.agent_state(fleet, 1)]
    assert decode_message(session.channels[state.channel_id], state.data)["seq"] == 4  # the latest
    scene_msg = got[keys.viz_scene(fleet)]
    channel = session.channels[scene_msg.channel_id]
    assert channel["encoding"] == "protobuf" and channel["schemaName"] == "foxglove.SceneUpdate"
    ids = [e["id"] for e in decode_message(channel, scene_msg.data)["entities"]]
    assert (
        sum(i.startswith("vehicle/") for i in ids) == 4
        and sum(i.startswith("edge/") for i in ids) == 5
    )
    assert {keys.viz_poses(fleet), keys.plant_truth(fleet)} <= set(got)
    assert feed.undecodable == 0


def test_stream_log_sends_the_whole_log_in_order_to_a_subscribed_viewer():
    want = [(r.topic, r.log_time_ns) for r in iter_records(OLD)]
    with LiveServer(port=0, backlog=len(want) + 100, channels=log_formats(OLD)) as server:
        result: dict = {}
        t = threading.Thread(
            target=lambda: result.update(r=stream_log(server, OLD, speed=float("inf"), wait_s=10.0))
        )
        t.start()
        session = watch(server.url, 30.0, until=lambda s: len(s.messages) >= len(want))
        t.join(30)
    got = [(session.channels[m.channel_id]["topic"], m.log_time_ns) for m in session.messages]
    assert result["r"].published == len(want)
    assert got == want
    formats = log_formats(OLD)
    for channel in session.channels.values():
        fmt = formats[channel["topic"]]
        assert (channel["schemaName"], channel["encoding"]) == (
            fmt.schema_name,
            fmt.message_encoding,
        )


# --- acceptance: real processes -----------------------------------------------------------------


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _url_from(proc: subprocess.Popen, pattern: str, timeout_s: float, lines: list[str]) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        lines.append(line)
        m = re.search(pattern, line)
        if m:
            return m.group(1)
    raise AssertionError("no URL in the output:\n" + "".join(lines))


def _drain(proc: subprocess.Popen, lines: list[str], timed: list | None = None):
    def run() -> None:
        for line in proc.stdout:
            lines.append(line)
            if timed is not None:
                timed.append((time.monotonic(), line))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.slow
def test_swarm_run_view_serves_scene_poses_and_state_at_10_hz(tmp_path):
    port = _free_tcp_port()
    fleet = new_fleet("view")
    ports = free_port_base(8)
    cmd = [
        PY,
        "-m",
        "swarm",
        "run",
        str(REPO / "scenarios" / "paper_square.toml"),
        "--out",
        str(tmp_path / "run"),
        "--duration",
        "12",
        "--fleet",
        fleet,
        "--view",
        str(port),
        "--agent-port-base",
        str(ports),
        "--plant-port-base",
        str(ports + 4),
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: list[str] = []
    try:
        url = _url_from(proc, r"live view: (ws://\S+)", 90, lines)
        timed: list[tuple[float, str]] = []
        reader = _drain(proc, lines, timed)
        scene, poses = keys.viz_scene(fleet), keys.viz_poses(fleet)
        wanted = {scene, poses, keys.agent_status(fleet, 1), keys.agent_state(fleet, 1)}

        def edges(s, m) -> int:
            channel = next(c for c in s.channels.values() if c["topic"] == scene)
            return sum(e["id"].startswith("edge/") for e in decode_message(channel, m.data)["entities"])

        # 60 scenes, the last 10 after the design came (the ground station uploads it once the
        # agents are up: on a loaded machine more than 60 scenes after the first truth; seen in
        # a clean-clone run of 2026-12-22, the last 10 of the first 60 scenes had no edge yet).
        checked = [0]  # the scene count last looked at (decode each new scene once)

        def done(s):
            scenes = s.by_topic(scene)
            if len(scenes) < 60 or len(scenes) == checked[0]:
                return False
            checked[0] = len(scenes)
            return all(edges(s, m) for m in scenes[-10:])

        session = watch(url, 60.0, subscribe=lambda t: t in wanted or "/agent/" in t, until=done)
        # A viewer connecting mid-run gets the design (uploaded once, long before) and the
        # latest state at once.
        design, state = keys.ground_design(fleet), keys.agent_state(fleet, 2)
        late_started = time.monotonic()
        late = watch(url, 5.0, until=lambda s: bool(s.by_topic(design) and s.by_topic(state)))
        arrivals = [ms[0].wall_s for ms in (late.by_topic(design), late.by_topic(state)) if ms]
        late_s = max(arrivals, default=late_started + 99.0) - late_started
    finally:
        proc.wait(120)
    reader.join(10)
    assert proc.returncode == 0, "".join(lines)
    # piped, `swarm run` prints plain progress lines at least every 5 s
    ticks = [t for t, line in timed if line.startswith("progress: t ")]
    assert len(ticks) >= 4, "".join(lines)
    assert max(b - a for a, b in itertools.pairwise(ticks)) < 5.0
    assert "\r" not in "".join(lines)
    assert wanted <= session.topics(), session.topics()
    scenes = session.by_topic(scene)
    assert len(scenes) >= 60, f"{len(scenes)} scenes"
    span = scenes[-1].wall_s - scenes[0].wall_s
    rate = (len(scenes) - 1) / span
    assert rate >= 10.0, f"{rate:.1f} Hz"
    channel = next(c for c in session.channels.values() if c["topic"] == scene)
    for m in scenes[-10:]:
        ids = [e["id"] for e in decode_message(channel, m.data)["entities"]]
        assert sum(i.startswith("vehicle/") for i in ids) == 4
        assert sum(i.startswith("edge/") for i in ids) == 5
    assert session.by_topic(poses) and session.by_topic(keys.agent_status(fleet, 1))
    assert late.by_topic(design) and late.by_topic(state), late.topics()
    assert late_s < 2.0, f"{late_s:.2f} s"
    got = late.by_topic(design)[0]
    assert decode_message(late.channels[got.channel_id], got.data)["fleet"] == fleet


@pytest.mark.slow
def test_swarm_replay_view_streams_the_log_in_order():
    want = [(r.topic, r.log_time_ns) for r in iter_records(OLD)]
    port = _free_tcp_port()
    cmd = [
        PY,
        "-m",
        "swarm",
        "replay",
        str(OLD),
        "--view",
        str(port),
        "--speed",
        "4",
        "--wait",
        "20",
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: list[str] = []
    try:
        url = _url_from(proc, r"on (ws://\S+)", 30, lines)
        _drain(proc, lines)
        session = watch(url, 60.0, until=lambda s: len(s.messages) >= len(want))
    finally:
        proc.wait(60)
    assert proc.returncode == 0, "".join(lines)
    got = [(session.channels[m.channel_id]["topic"], m.log_time_ns) for m in session.messages]
    assert got == want
    span = session.messages[-1].wall_s - session.messages[0].wall_s
    log_span = (want[-1][1] - want[0][1]) / 1e9
    assert span == pytest.approx(log_span / 4, rel=0.3)  # at the replay speed


def test_the_foxglove_layout_opens_on_the_fleet_demo_channels():
    import json

    layout = json.loads((REPO / "config" / "foxglove" / "layout.json").read_text())

    def panels(node):
        if isinstance(node, str):
            return [node]
        return panels(node["first"]) + panels(node["second"])

    ids = panels(layout["layout"])
    assert set(ids) == set(layout["configById"])
    assert {i.split("!")[0] for i in ids} >= {"3D", "Plot", "StateTransitions", "RawMessages"}
    text = json.dumps(layout["configById"])
    topics = set(re.findall(r"swarm/demo/[a-z0-9/]+?(?=[.\"])", text))
    assert keys.viz_scene("demo") in topics and keys.agent_status("demo", 1) in topics
    for topic in topics:  # every topic is one the recording and the live view carry
        assert message_type_for_key(topic) is not None or "/viz/" in topic, topic
