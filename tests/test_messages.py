"""Wire messages: round trips, strict typed decode, JSON schemas for the recorder."""

from __future__ import annotations

import json

import msgspec
import pytest

from swarm import messages as m
from swarm.errors import WireError


def _examples() -> list[msgspec.Struct]:
    state = m.AgentState(
        agent_id=1, seq=3, stamp_ns=10, lat_deg=52.1, lon_deg=6.5, alt_m=12.0,
        velocity_ned_m_s=[1.0, 0.0, 0.0], yaw_rad=0.3, position_local_ned_m=[0.0, 1.0, -10.0],
    )
    edge = m.ConfigEdge(edge=1, tail=1, head=2, d_star_m=15.0, mu=m.MuComponents(rotation=-1.0))
    return [
        state,
        m.ControlReport(
            agent_id=1, seq=1, stamp_ns=11, t_s=0.5, config_id=2,
            own_state=m.NeighbourInput(agent_id=1, seq=3, stamp_ns=10),
            neighbours=[m.NeighbourInput(agent_id=2, seq=4, stamp_ns=9)],
            edges=[m.EdgeReport(edge=1, neighbour=2, role="tail", z_body_m=[15.0, 0.0, 0.0],
                                measured_m=15.0, desired_m=15.0, error_m=0.0, mu=-1.0)],
            command_body_m_s=[0.0, -1.0, 0.0],
            timing=m.LoopTiming(period_s=0.02, jitter_s=0.0, compute_s=0.001, data_age_s=0.004),
        ),
        m.AgentStatus(agent_id=1, stamp_ns=1, state="running", dropped={"AgentState": 2}),
        m.AgentConfig(
            fleet="f", agent_id=1, config_id=2, dims=2, edges=[edge], gain=5.0,
            scaling=m.ScalingSine(amplitude=0.26667, omega=1.5),
        ),
        m.ConfigAck(agent_id=1, config_id=2, ok=False, reason="edge 3 is not incident"),
        m.FleetCommand(cmd_id="a", kind="start", issued_ns=5, t0_ns=6),
        m.CommandAck(cmd_id="a", agent_id=1, kind="start", ok=True),
        m.DesignRecord(
            fleet="f", scenario="s", stamp_ns=1, dims=2, positions=[[0.0, 0.0], [15.0, 0.0]],
            gain=5.0, velocity=[0.0, 0.0], angular_velocity=0.1,
            scaling=m.ScalingRamp(scale_to=2.0, duration_s=4.0),
            edges=[m.DesignEdge(id=1, tail=1, head=2, distance=15.0,
                                mu=m.MuComponents(), mu_tilde=m.MuComponents())],
        ),
        m.PauseWish(agent_id=2, seq=3, stamp_ns=5, t0_ns=1, wishing=True, cause="ground hold",
                    since_ns=4, mission_ns=3, anchor_ns=1, paused=True),
        m.ClockSample(stamp_ns=1, step=0, period_ns=20_000_000, speed=None, members=[1], dropped=[]),
        m.ClockSample(stamp_ns=1, step=0, period_ns=20_000_000, gate_ns=1),
        m.LockstepGate(op="arm", at_ns=[5, 6]),
        m.LockstepGate(op="release", gate_ns=5, leave=[2], join=[], mute=[2]),
        m.LockstepGateReply(ok=False, sim_ns=3, reason="gate past"),
        m.FleetEvent(stamp_ns=2, t_s=8.0, kind="fault", process="agent2", agent=2, action="kill", detail="faults[0]"),
        m.FleetEvent(stamp_ns=3, t_s=None, kind="exit", process="agent2", agent=2, exit_code=-9),
        m.TruthFrame(stamp_ns=1, t=None, vehicles=[
            m.TruthVehicle(id=1, position=[0.0, 0.0, -10.0], velocity=[0.0, 0.0, 0.0], yaw=0.0)]),
    ]


@pytest.mark.parametrize("msg", _examples(), ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    data = m.encode(msg)
    assert m.decode(data, type(msg)) == msg
    assert json.loads(data)["v"] == m.SCHEMA_VERSION


def test_every_type_has_an_example_and_a_schema():
    covered = {type(x) for x in _examples()}
    assert covered == set(m.MESSAGE_TYPES.values())
    for kind in m.MESSAGE_TYPES.values():
        schema = m.json_schema(kind)
        assert "$defs" in schema or "properties" in schema


def test_truth_keeps_the_contract_keys():
    frame = _examples()[-1]
    data = json.loads(m.encode(frame))
    assert set(data) == {"stamp_ns", "t", "vehicles", "v"}
    assert set(data["vehicles"][0]) == {"id", "position", "velocity", "yaw"}


def test_decode_names_the_field():
    cfg = json.loads(m.encode(_examples()[3]))
    cfg["edges"][0]["d_star_m"] = "far"
    with pytest.raises(WireError, match=r"\$\.edges\[0\]\.d_star_m"):
        m.decode(json.dumps(cfg), m.AgentConfig)
    cfg["edges"][0]["d_star_m"] = -1.0
    with pytest.raises(WireError, match="d_star_m"):
        m.decode(json.dumps(cfg), m.AgentConfig)


def test_unknown_keys_and_versions_are_refused():
    data = json.loads(m.encode(_examples()[5]))
    with pytest.raises(WireError, match="unknown field `extra`|Object contains unknown field"):
        m.decode(json.dumps({**data, "extra": 1}), m.FleetCommand)
    with pytest.raises(WireError, match="schema version 99"):
        m.decode(json.dumps({**data, "v": 99}), m.FleetCommand)


def test_non_finite_numbers_are_refused_at_the_source():
    bad = m.FleetCommand(cmd_id="x", kind="hold", issued_ns=1)
    assert m.decode(m.encode(bad), m.FleetCommand) == bad
    state = _examples()[0]
    state.yaw_rad = float("nan")
    with pytest.raises(WireError, match="non-finite"):
        m.encode(state)
    # beside the nulls of None fields too, wherever the number is
    report = next(x for x in _examples() if isinstance(x, m.ControlReport))
    report.mission_t0_ns = report.coast_body_m_s = None
    assert b"null" in m.encode(report)
    for bad in (float("nan"), float("inf"), -float("inf")):
        for where in ("command", "edge", "timing"):
            broken = msgspec.structs.replace(report, command_body_m_s=list(report.command_body_m_s))
            if where == "command":
                broken.command_body_m_s[1] = bad
            elif where == "edge":
                broken.edges = [msgspec.structs.replace(broken.edges[0], z_body_m=[1.0, bad])]
            else:
                broken.timing = msgspec.structs.replace(broken.timing, jitter_s=bad)
            with pytest.raises(WireError, match="non-finite"):
                m.encode(broken)
