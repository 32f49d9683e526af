"""Old and new logs: report, plot and replay --verify read both.

tests/data/old_run.mcap is a real 3 s `swarm run` of the paper square recorded before the
foxglove-sdk (commit 585a723): its viz/ channels are JSON with the hand-copied JSON schemas.
The new log is the same samples fed through today's recorder, so its viz/ channels are the
SDK's protobuf messages.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from foxglove_client import decode_protobuf
from mcap.reader import make_reader

from swarm.commands.plot import main as plot_main
from swarm.net import keys
from swarm.recording.mcap_io import RunWriter, fleet_of_topic, iter_records, summarize
from swarm.recording.recorder import Recorder
from swarm.recording.replay import verify
from swarm.recording.report import build_report

OLD = Path(__file__).parent / "data" / "old_run.mcap"


def _rerecord(src: Path, out: Path) -> None:
    """Every non-viz sample of src through the recorder's own sample path, at its receive time."""
    fleet = next(f for r in iter_records(src) if (f := fleet_of_topic(r.topic)))
    recorder = Recorder(None, fleet, out)  # type: ignore[arg-type]  # no session: fed by hand
    with RunWriter(out) as writer:
        for rec in iter_records(src, lambda t: "/viz/" not in t):
            recorder._handle(writer, rec.topic, rec.data, rec.log_time_ns)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    new = tmp_path_factory.mktemp("new") / "run.mcap"
    _rerecord(OLD, new)
    return {"old": OLD, "new": new}


def test_the_two_logs_differ_only_in_the_viz_encoding(logs):
    old, new = summarize(logs["old"]), summarize(logs["new"])
    fleet = next(f for t in old.channels if (f := fleet_of_topic(t)))
    scene = keys.viz_scene(fleet)
    assert old.channels[scene].message_encoding == "json"
    assert old.channels[scene].schema_encoding == "jsonschema"
    assert new.channels[scene].message_encoding == "protobuf"
    assert new.channels[scene].schema_name == "foxglove.SceneUpdate"
    for topic, ch in old.channels.items():
        if "/viz/" not in topic:
            assert new.channels[topic].count == ch.count, topic
    first = next(iter_records(logs["new"], [scene]))
    msg = decode_protobuf(first.schema_name, new.channels[scene].schema_data, first.data)
    assert sum(e["id"].startswith("vehicle/") for e in msg["entities"]) == 4


@pytest.mark.parametrize("which", ["old", "new"])
def test_both_are_valid_mcap_for_a_seeking_reader(logs, which):
    with open(logs[which], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 1000
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
    want = "protobuf" if which == "new" else "jsonschema"
    assert schemas["foxglove.SceneUpdate"] == schemas["foxglove.PosesInFrame"] == want
    assert schemas["swarm.AgentState"] == "jsonschema"


@pytest.mark.parametrize("which", ["old", "new"])
def test_report_reads_both(logs, which):
    rep = build_report(logs[which])
    assert rep["agents"] == 4
    assert rep["formation"]["steady_state_max_abs_error_m"] < 0.5


@pytest.mark.parametrize("which", ["old", "new"])
def test_replay_verify_reads_both(logs, which):
    result = verify(logs[which], 1e-9)
    assert result.ok, result.text()


@pytest.mark.parametrize("which", ["old", "new"])
def test_plot_reads_both(logs, which, tmp_path):
    out = tmp_path / "formation.png"
    assert plot_main([str(logs[which]), "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000
