"""RunWriter and the tolerant readers on real MCAP files (no processes: fast)."""

from __future__ import annotations

import json
import os

import pytest
from mcap.reader import make_reader
from support import wait_for

from swarm.commands.recover import main as recover_main
from swarm.errors import RecordingError
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    CommandAck,
    ControlReport,
    DesignRecord,
    FleetCommand,
    ScalingNone,
    TruthFrame,
    encode,
)
from swarm.net import keys
from swarm.recording.mcap_io import (
    ReadState,
    RunWriter,
    SeqGaps,
    iter_messages,
    iter_records,
    message_type_for_key,
    read_metadata,
    rewrite_fleet,
    schema_for_key,
    summarize,
    topic_matches,
)
from swarm.recording.recover import recover


def _state(seq: int, agent: int = 1) -> AgentState:
    return AgentState(
        agent_id=agent,
        seq=seq,
        stamp_ns=1_000 + seq,
        lat_deg=52.0,
        lon_deg=6.0,
        alt_m=10.0,
        velocity_ned_m_s=[1.0, 0.0, 0.0],
        yaw_rad=0.0,
    )


def _fields(msg) -> dict:
    return {f: getattr(msg, f) for f in msg.__struct_fields__}


def _design(fleet: str = "f") -> DesignRecord:
    return DesignRecord(
        fleet=fleet,
        scenario="s",
        stamp_ns=5,
        dims=2,
        positions=[[0.0, 0.0], [1.0, 0.0]],
        gain=1.0,
        velocity=[0.0, 0.0],
        angular_velocity=0.0,
        scaling=ScalingNone(),
        edges=[],
    )


def test_message_type_for_every_key_of_the_layout():
    f = "fx"
    assert message_type_for_key(keys.agent_state(f, 3)) is AgentState
    assert message_type_for_key(keys.agent_control(f, 3)) is ControlReport
    assert message_type_for_key(keys.agent_status(f, 12)) is AgentStatus
    assert message_type_for_key(keys.agent_ack(f, 1)) is CommandAck
    assert message_type_for_key(keys.agent_config_active(f, 2)) is AgentConfig
    assert message_type_for_key(keys.fleet_cmd(f)) is FleetCommand
    assert message_type_for_key(keys.ground_design(f)) is DesignRecord
    assert message_type_for_key(keys.plant_truth(f)) is TruthFrame
    for other in (keys.agent_config(f, 2), keys.viz_scene(f), "swarm/fx", "other/fx/cmd", "x"):
        assert message_type_for_key(other) is None, other
    assert schema_for_key(keys.viz_scene(f))[0] == "foxglove.SceneUpdate"
    assert schema_for_key(keys.viz_poses(f))[0] == "foxglove.PosesInFrame"
    assert schema_for_key("swarm/fx/something/else")[0] == "swarm.Untyped"
    name, data = schema_for_key(keys.agent_state(f, 1))
    assert name == "swarm.AgentState" and "stamp_ns" in json.loads(data)["$defs"]["AgentState"]["properties"]


def test_topic_patterns_and_fleet_rewrite():
    t = "swarm/f1/agent/3/state"
    assert topic_matches(t, ["swarm/*/agent/*/state"])
    assert topic_matches(t, ["swarm/**"]) and topic_matches(t, ["**/state"])
    assert topic_matches(t, ["swarm/f1/agent/3/state/**"])  # '**' also matches nothing
    assert not topic_matches(t, ["swarm/*/viz/**"]) and not topic_matches(t, ["swarm/*/state"])
    assert rewrite_fleet(t, "g2") == "swarm/g2/agent/3/state"
    with pytest.raises(RecordingError, match="not a swarm"):
        rewrite_fleet("other/x", "g2")


def test_round_trip_channels_schemas_sequences_times(tmp_path):
    path = tmp_path / "run.mcap"
    with RunWriter(path) as w:
        for seq in range(5):
            w.write(keys.agent_state("f", 1), _state(seq), log_time_ns=2_000 + seq, publish_time_ns=1_000 + seq)
        w.write(keys.agent_state("f", 2), encode(_state(0, agent=2)), log_time_ns=3_000)  # bytes
        w.write(keys.ground_design("f"), _design(), log_time_ns=4_000)
        w.metadata("scenario", {"toml": "name = 'x'\n", "path": ""})
    with open(path, "rb") as f:
        reader = make_reader(f)  # the seeking reader: a complete, indexed file
        summary = reader.get_summary()
        assert summary.statistics.message_count == 7 and summary.statistics.channel_count == 3
        seqs: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert schema.name == "swarm." + message_type_for_key(channel.topic).__name__
            seqs.setdefault(channel.topic, []).append(message.sequence)
    assert seqs[keys.agent_state("f", 1)] == [0, 1, 2, 3, 4]
    assert seqs[keys.agent_state("f", 2)] == [0]
    recs = list(iter_records(path, [keys.agent_state("f", 1)]))
    assert [r.log_time_ns for r in recs] == [2_000, 2_001, 2_002, 2_003, 2_004]
    assert [r.publish_time_ns for r in recs] == [1_000, 1_001, 1_002, 1_003, 1_004]
    assert recs[0].data == encode(_state(0))
    other = next(iter_records(path, [keys.agent_state("f", 2)]))
    assert other.publish_time_ns == other.log_time_ns == 3_000  # default publish time
    meta = read_metadata(path)
    assert meta["scenario"]["toml"] == "name = 'x'\n"
    assert json.loads(meta["design"]["json"])["fleet"] == "f"  # written with the DesignRecord
    state = ReadState()
    assert len(list(iter_messages(path, state=state))) == 7
    assert state.complete and not state.truncated


def test_writer_refuses_bad_input(tmp_path):
    w = RunWriter(tmp_path / "a.mcap")
    with pytest.raises(RecordingError, match="not strings"):
        w.metadata("m", {"n": 3})  # type: ignore[dict-item]
    import numpy as np

    with pytest.raises(RecordingError, match="cannot encode AgentState"):
        w.write("swarm/f/agent/1/state", _state(0).__class__(**{**_fields(_state(0)), "yaw_rad": np.float64(1)}), 1)
    with pytest.raises(RecordingError, match="cannot record a dict"):
        w.write("swarm/f/cmd", {"x": 1}, 1)  # type: ignore[arg-type]
    w.close()
    w.close()  # idempotent
    with pytest.raises(RecordingError, match="after close"):
        w.write("swarm/f/cmd", b"{}", 1)
    with pytest.raises(RecordingError, match="cannot create"):
        RunWriter(tmp_path / "a.mcap" / "sub.mcap")
    (tmp_path / "text.mcap").write_text("hello, not an mcap file")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(iter_messages(tmp_path / "text.mcap"))


def test_only_a_design_record_on_the_design_key_becomes_metadata(tmp_path):
    """Garbage on ground/design (not UTF-8, JSON that is no DesignRecord, nesting 100k deep)
    is written as it came; the metadata "design" stays the last real DesignRecord."""
    path = tmp_path / "run.mcap"
    key = keys.ground_design("f")
    garbage = [
        b'\xff\xfe{"v": 1}',
        b'{"v": 1, "fleet": "f"}',
        b"[" * 100_000 + b"]" * 100_000,
        encode(_design()).replace(b'"v":1', b'"v":2'),  # a design of another schema version
    ]
    with RunWriter(path) as w:
        w.write(key, garbage[0], log_time_ns=1)  # before any design: no metadata at all
        assert "design" not in read_metadata(path)
        w.write(key, _design(), log_time_ns=2)
        for n, payload in enumerate(garbage[1:], start=3):
            w.write(key, payload, log_time_ns=n)
        w.write(keys.agent_state("f", 1), _state(0), log_time_ns=9)  # the writer still works
    assert [r.data for r in iter_records(path, [key])] == [garbage[0], encode(_design()), *garbage[1:]]
    state = ReadState()
    meta = read_metadata(path, state)
    assert state.complete and not state.truncated
    assert meta["design"] == {"json": encode(_design()).decode(), "topic": key}
    assert summarize(path).messages == 6


def _data_section_end(path) -> int:
    """Where the summary starts: cutting before it is what a killed writer leaves."""
    from mcap.records import Footer

    from swarm.recording.mcap_io import raw_records

    footer = [r for r in raw_records(path, ReadState()) if isinstance(r, Footer)][0]
    return footer.summary_start


def _messages_file(path, n: int = 60, flush_every: int = 1) -> list[tuple]:
    with RunWriter(path, chunk_flush_s=3600) as w:
        for seq in range(n):
            w.write(keys.agent_state("f", 1 + seq % 3), _state(seq), log_time_ns=10_000 + seq)
            if seq % flush_every == flush_every - 1:
                w.flush()
        w.metadata("late", {"k": "v"})
    return list(iter_messages(path))


def test_truncated_files_yield_every_complete_chunk_and_stop_quietly(tmp_path):
    full_path = tmp_path / "full.mcap"
    full = _messages_file(full_path, n=60, flush_every=5)
    assert len(full) == 60
    data = full_path.read_bytes()
    seen = set()
    for cut in range(0, _data_section_end(full_path), 97):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        state = ReadState()
        got = list(iter_messages(part, state=state))
        assert got == full[: len(got)], cut  # a prefix, in order
        assert len(got) % 5 == 0  # whole chunks only
        assert state.truncated and not state.complete
        seen.add(len(got))
    assert len(seen) > 5


def test_chunks_are_closed_by_time_so_a_killed_writer_loses_little(tmp_path):
    path = tmp_path / "live.mcap"
    w = RunWriter(path, chunk_flush_s=0.05)
    try:
        for seq in range(10):
            w.write(keys.agent_state("f", 1), _state(seq), log_time_ns=seq)

        def readable_now() -> int:
            w.tick()
            snapshot = tmp_path / "snapshot.mcap"
            snapshot.write_bytes(path.read_bytes())  # what a SIGKILL would leave on disk
            return len(list(iter_messages(snapshot)))

        assert wait_for(lambda: readable_now() == 10, 10, "the chunk to be closed by time")
    finally:
        w.close()


def test_recover_rewrites_a_truncated_file_into_a_valid_one(tmp_path, capsys):
    src = tmp_path / "run.mcap"
    with RunWriter(src, chunk_flush_s=3600) as w:
        w.write(keys.ground_design("f"), _design(), log_time_ns=1)
        for seq in range(40):
            w.write(keys.agent_state("f", 1), _state(seq), log_time_ns=1_000_000_000 + seq * 20_000_000)
            if seq % 10 == 9:
                w.flush()
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(_data_section_end(src) * 0.6)])
    expected = list(iter_messages(cut))
    assert 0 < len(expected) < 41
    result = recover(cut)
    assert result.out == str(tmp_path / "cut.recovered.mcap")
    assert result.truncated and result.messages == len(expected)
    with open(result.out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(expected)
        assert [m.sequence for _, c, m in reader.iter_messages() if c.topic.endswith("state")] == list(
            range(len(expected) - 1)
        )
    assert list(iter_messages(result.out)) == expected
    assert "design" in read_metadata(result.out)
    assert summarize(result.out).state.complete

    # the CLI prints the count and span; -o onto the input rewrites it in place
    assert recover_main([str(cut), "-o", str(cut)]) == 0
    out = capsys.readouterr().out
    assert f"recovered {len(expected)} messages" in out and "input truncated" in out
    assert "spanning " in out
    assert summarize(cut).state.complete and list(iter_messages(cut)) == expected
    # a complete file comes through whole
    whole = recover(src, tmp_path / "whole.mcap")
    assert whole.messages == 41 and not whole.truncated
    assert whole.span_s == pytest.approx(39 * 0.02 + 1.0 - 1e-9)
    with pytest.raises(RecordingError, match="no such file"):
        recover(tmp_path / "missing.mcap")
    (tmp_path / "notes.txt").write_text("ab")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(tmp_path / "notes.txt")
    assert not (tmp_path / "notes.recovered.txt").exists()  # nothing written


def test_recover_of_a_header_only_file(tmp_path):
    src = tmp_path / "empty.mcap"
    w = RunWriter(src)
    w._file.flush()  # killed right after start: only the magic and the header are on disk
    data = src.read_bytes()
    w.close()
    src.write_bytes(data)
    result = recover(src, tmp_path / "fixed.mcap")
    assert result.messages == 0 and summarize(tmp_path / "fixed.mcap").state.complete
    os.remove(tmp_path / "fixed.mcap")


def test_seq_gaps_counts_missing_reordered_and_restarts():
    g = SeqGaps()
    for seq in [0, 1, 2, 5, 6, 4, 7, 0, 1, 3]:
        g.see("a", seq)
    assert g.gaps["a"] == 2  # 3 and 4 missing, 4 came late, then 2 missing after the restart
    assert g.reordered["a"] == 1 and g.restarts["a"] == 1
    assert g.total == 2
