"""[safety] (issue 16): the separation guard and the geofence.

Unit tests: the scenario keys and their errors, the refusals before take-off (the initial
condition and the desired motion, naming the pair and the time, or the agent and the fence
side), each agent's share of the fence in its home frame, the agent's hold decision on crafted
states through compute_command, the plant's and the report's counts on crafted truth.
The slow test flies scenarios/separation_guard.toml in lockstep (deterministic): two neighbours
that the law alone would bring to 6.9 m hold before 8 m.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import msgspec
import numpy as np
import pytest
from support import PY, REPO, free_port_base, new_fleet

from swarm import geo
from swarm.errors import ScenarioError
from swarm.formation import control, safety
from swarm.formation.design import design_formation
from swarm.formation.plan import make_agent_configs
from swarm.formation.scenario import bundled, load_scenario, parse_scenario
from swarm.messages import (
    AgentConfig,
    AgentState,
    ConfigEdge,
    ConfigSafety,
    ControlReport,
    MuComponents,
    decode,
)
from swarm.recording.mcap_io import iter_messages

SQUARE = bundled("paper_square").read_text()  # sides breathe 11..19 m; the start: >= 11.5 m apart
GUARD = REPO / "scenarios" / "separation_guard.toml"


def _with(extra: str, base: str = SQUARE):
    return parse_scenario(base + "\n[safety]\n" + extra + "\n")


def _refused(extra: str, base: str = SQUARE) -> str:
    with pytest.raises(ScenarioError) as info:
        _with(extra, base)
    return str(info.value)


# --- keys and refusals ------------------------------------------------------------------------


def test_no_safety_table_means_no_limits():
    scn = parse_scenario(SQUARE)
    assert scn.safety is None
    configs = make_agent_configs(scn, design_formation(scn), "f", 1)
    assert all(c.safety is None for c in configs.values())


def test_the_keys_parse_with_their_defaults():
    scn = _with("min_separation_m = 2.0\n[safety.geofence]\nfloor_m = 5\nceiling_m = 30\nradius_m = 40")
    s = scn.safety
    assert s.min_separation_m == 2.0
    assert s.lookahead_s == pytest.approx(2 / 50.0)  # two control periods
    f = s.geofence
    assert (f.floor_m, f.ceiling_m, f.radius_m) == (5.0, 30.0, 40.0)
    assert f.centre_m == pytest.approx(tuple(scn.initial_positions_m.mean(axis=0)))  # around the start
    box = _with("[safety.geofence]\nx_m = [-10, 30]\ny_m = [-10, 30]").safety.geofence
    assert box.x_m == (-10.0, 30.0) and box.y_m == (-10.0, 30.0) and box.radius_m is None


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        ("min_separation_m = -1", "safety.min_separation_m = -1 must be >= 0"),
        ("min_separation_m = nan", "safety.min_separation_m = nan is not a finite number"),
        ("bogus = 1", "safety.bogus: unknown key"),
        ("min_separation_m = 'x'", "safety.min_separation_m: expected `float`"),
        ("lookahead_s = 0.001", "safety.lookahead_s = 0.001 must be in [0.02, 10] s"),
        ("[safety.geofence]", "safety.geofence: is empty"),
        ("[safety.geofence]\nfloor_m = 20\nceiling_m = 5", "safety.geofence.floor_m = 20 must be below safety.geofence.ceiling_m = 5"),
        ("[safety.geofence]\nx_m = [3]", "safety.geofence.x_m = [3.0]: give [min, max]"),
        ("[safety.geofence]\ny_m = [5, -5]", "safety.geofence.y_m = [5, -5]: min must be < max"),
        ("[safety.geofence]\nx_m = [-9, 29]\nradius_m = 30", "give a box (x_m, y_m) or a radius (radius_m), not both"),
        ("[safety.geofence]\ncentre_m = [0, 0]", "safety.geofence.centre_m: only with radius_m"),
        ("[safety.geofence]\nradius_m = 0", "safety.geofence.radius_m = 0 must be > 0"),
        ("[safety.geofence]\nwall = 1", "safety.geofence.wall: unknown key"),
    ],
)
def test_bad_values_name_the_key_and_the_value(extra, expect):
    assert expect in _refused(extra)


def test_an_initial_condition_closer_than_the_limit_is_refused_naming_the_pair():
    # The square's start (perturbation 3 m, seed 0): agents 1 and 2 are the closest, 11.5 m.
    msg = _refused("min_separation_m = 12.0")
    assert msg == "safety.min_separation_m = 12: agents 1 and 2 start 11.5 m apart (initial)"


def test_a_desired_motion_closer_than_the_limit_is_refused_naming_the_pair_and_the_time():
    # The sides breathe down to 15 (1 - 0.26667) = 11.0 m at t = pi / 1.5 (3 / 2)... first below 11.2 m at 2.93 s.
    msg = _refused("min_separation_m = 11.2")
    assert msg == (
        "safety.min_separation_m = 11.2: the desired motion brings agents 1 and 2 to 11.2 m at t = 2.930 s"
    )
    assert _with("min_separation_m = 10.9").safety.min_separation_m == 10.9  # the minimum is 11.0 m


def test_pairs_that_are_not_edges_count_and_morphs_are_sampled():
    # square_phases morphs the square; its non-edge diagonal 2-4 is a pair like any other.
    text = (REPO / "scenarios" / "square_phases.toml").read_text().replace("perturbation_m = 1.0", "perturbation_m = 0.0")
    scn = parse_scenario(text)
    from swarm.formation.phases import desired_positions_m, mission_phases

    phases = mission_phases(scn)
    times = np.arange(0.0, scn.duration_s + 1e-9, 0.01)
    closest = min(safety.closest_pair(desired_positions_m(phases, float(t)))[0] for t in times)
    assert closest < 14.9  # the morph passes below the square's and the rhombus's 15 m sides
    assert _with(f"min_separation_m = {closest - 0.01:.4f}", text).safety is not None
    msg = _refused(f"min_separation_m = {closest + 0.01:.4f}", text)
    assert "the desired motion brings agents" in msg, msg


def test_the_fence_refuses_a_start_outside_it_naming_the_agent_and_the_side():
    assert _refused("[safety.geofence]\nceiling_m = 9") == (
        "safety.geofence: agent 1 starts outside the fence: altitude 10.00 m above the ceiling 9 m (initial)"
    )
    assert _refused("[safety.geofence]\nfloor_m = 12") == (
        "safety.geofence: agent 1 starts outside the fence: altitude 10.00 m below the floor 12 m (initial)"
    )
    assert "agent 3 starts outside the fence: x = 16.88 m above the box's x limit 14 m" in _refused(
        "[safety.geofence]\nx_m = [-5, 14]\ny_m = [-5, 25]"
    )


def test_the_fence_refuses_a_desired_motion_that_leaves_it():
    # The start is inside [-4, 19]^2, but the spinning, breathing square reaches x = 19 m.
    msg = _refused("[safety.geofence]\nx_m = [-4, 19]\ny_m = [-4, 19]")
    assert msg.startswith("safety.geofence: the desired motion takes agent 2 outside the fence at t = 4.46")
    assert "above the box's x limit 19 m" in msg
    assert _with("[safety.geofence]\nx_m = [-8, 23]\ny_m = [-8, 23]").safety.geofence is not None


def test_in_3d_the_fence_judges_each_agents_altitude_above_the_ground():
    # The tetrahedron flies at agents.altitude_m + z: agent 4 starts at 22.4 m and climbs at 0.2 m/s.
    text = bundled("tetrahedron_3d").read_text()
    assert _refused("[safety.geofence]\nceiling_m = 15", text) == (
        "safety.geofence: agent 4 starts outside the fence: altitude 22.40 m above the ceiling 15 m (initial)"
    )
    msg = _refused("[safety.geofence]\nceiling_m = 25", text)
    assert msg.startswith("safety.geofence: the desired motion takes agent 4 outside the fence at t = 12.5")
    assert msg.endswith("above the ceiling 25 m")
    assert _with("[safety.geofence]\nceiling_m = 31\nfloor_m = 2", text).safety.geofence.ceiling_m == 31.0


def test_the_bundled_guard_scenario_is_accepted_though_its_convergence_passes_close():
    scn = load_scenario(GUARD)
    assert scn.safety.min_separation_m == 8.0
    assert safety.closest_pair(scn.initial_positions_m)[0] >= 8.0  # the start is clear
    from swarm.formation.sim import simulate

    p = simulate(scn, "sampled").positions_m  # the law alone, no guard
    d23 = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    assert d23.min() < 7.0  # what the guard must prevent


# --- the agents' shares ----------------------------------------------------------------------


def test_each_agent_gets_the_fence_in_its_own_home_frame():
    scn = _with("min_separation_m = 2\n[safety.geofence]\nfloor_m = 5\nx_m = [-10, 30]\ny_m = [-20, 40]")
    configs = make_agent_configs(scn, design_formation(scn), "f", 1)
    for i, cfg in configs.items():
        hx, hy = scn.initial_positions_m[i - 1]
        s = cfg.safety
        assert s.min_separation_m == 2.0 and s.lookahead_s == pytest.approx(0.04) and s.floor_m == 5.0
        assert s.ceiling_m is None and s.radius_m is None and s.centre_ned_m == []
        assert s.north_m == pytest.approx([-10 - hx, 30 - hx]) and s.east_m == pytest.approx([-20 - hy, 40 - hy])
        assert control.check_config(cfg, fleet="f", agent_id=i) == ""
    radius = _with("[safety.geofence]\nradius_m = 40\ncentre_m = [1, 2]")
    cfg = make_agent_configs(radius, design_formation(radius), "f", 1)[3]
    assert cfg.safety.centre_ned_m == pytest.approx([1 - radius.initial_positions_m[2, 0], 2 - radius.initial_positions_m[2, 1]])


def test_an_old_config_decodes_without_limits_and_a_bad_share_is_refused():
    cfg = _config(1)
    old = msgspec.json.decode(msgspec.json.encode(cfg))
    del old["safety"]
    assert decode(msgspec.json.encode(old), AgentConfig).safety is None
    bad = msgspec.structs.replace(cfg, safety=ConfigSafety(floor_m=10, ceiling_m=5))
    assert control.check_config(bad, fleet="unit", agent_id=1) == "safety: floor_m = 10 must be below ceiling_m = 5"
    bad = msgspec.structs.replace(cfg, safety=ConfigSafety(radius_m=5.0))
    assert "centre_ned_m" in control.check_config(bad, fleet="unit", agent_id=1)


# --- the agent's hold decision (compute_command on crafted states) ------------------------------

ORIGIN = geo.Geodetic(47.397742, 8.545594, 488.0)
T0_NS = 1_700_000_000_000_000_000
NOW_NS = T0_NS + 3_000_000_000
ALT_M = 10.0


def _config(agent_id: int, share: ConfigSafety | None = None) -> AgentConfig:
    """Agents 1 and 2 joined by one edge of 10 m, no motion: the law pulls them to 10 m."""
    edge = ConfigEdge(edge=1, tail=1, head=2, d_star_m=10.0, mu=MuComponents())
    return AgentConfig(
        fleet="unit", agent_id=agent_id, config_id=1, dims=2, edges=[edge], gain=1.0,
        altitude_m=ALT_M, hold_lead_s=0.0, safety=share,
    )


def _state(agent_id: int, north_m: float, east_m: float = 0.0, vel=(0.0, 0.0, 0.0), home=(0.0, 0.0)) -> AgentState:
    ned = np.array([north_m, east_m, -ALT_M])
    g = geo.ned_to_geodetic(ORIGIN, ned)
    local = ned - np.array([home[0], home[1], 0.0])
    return AgentState(
        agent_id=agent_id, seq=1, stamp_ns=NOW_NS, lat_deg=g.lat_deg, lon_deg=g.lon_deg, alt_m=g.alt_m,
        velocity_ned_m_s=list(vel), yaw_rad=0.0, position_local_ned_m=[float(x) for x in local],
    )


def _tick(share: ConfigSafety | None, own: AgentState, other: AgentState):
    return control.compute_command(_config(own.agent_id, share), own, {other.agent_id: other}, NOW_NS, T0_NS)


def test_a_neighbour_inside_the_limit_holds_the_agent_while_closing_and_lets_it_open():
    share = ConfigSafety(min_separation_m=8.0, lookahead_s=0.04)
    # 7.5 m apart, the neighbour coming at 3 m/s (the law moves agent 1 away at only 2.5 m/s).
    out = _tick(share, _state(1, 0.0), _state(2, 7.5, vel=(-3.0, 0.0, 0.0)))
    assert out.holding and out.hold_reason == "separation: neighbour 2 at 7.50 m, 7.48 m in 0.04 s (limit 8 m)"
    assert np.allclose(out.command_body_m_s[:2], 0.0)
    assert out.edges and out.edges[0].measured_m == pytest.approx(7.5, abs=1e-3)  # still reported
    # The neighbour still: the law opens the distance (7.5 < d* = 10), which is always allowed.
    opening = _tick(share, _state(1, 0.0), _state(2, 7.5))
    assert not opening.holding and control.ned_from_body(opening.command_body_m_s, 0.0)[0] < 0.0


def test_the_agent_holds_before_the_limit_on_what_the_lookahead_predicts():
    share = ConfigSafety(min_separation_m=8.0, lookahead_s=0.04)
    # 8.05 m apart, the neighbour closing at 5 m/s while the law moves agent 1 away at
    # c (d* - d) = 1.95 m/s: 8.05 - 3.05 * 0.04 = 7.93 m within 0.04 s -> hold now, at 8.05 m.
    out = _tick(share, _state(1, 0.0), _state(2, 8.05, vel=(-5.0, 0.0, 0.0)))
    assert out.holding
    assert out.hold_reason == "separation: neighbour 2 at 8.05 m, 7.93 m in 0.04 s (limit 8 m)"
    # The same distance, the neighbour still: the law pushes apart (8.05 < 10): it flies.
    assert not _tick(share, _state(1, 0.0), _state(2, 8.05)).holding
    # Without a guard the agent flies whatever the distance.
    assert not _tick(None, _state(1, 0.0), _state(2, 7.5, vel=(-3.0, 0.0, 0.0))).holding


def test_the_agent_holds_for_a_neighbour_that_may_stop():
    # With d* = 2 m the law pulls agent 1 after its neighbour at c (d - d*) = 6.1 m/s while the
    # neighbour flies away at 6 m/s: 8.1 m now and then, but if the neighbour stops this tick
    # (it may hold), agent 1's command alone reaches 7.86 m within the lookahead.
    share = ConfigSafety(min_separation_m=8.0, lookahead_s=0.04)
    cfg = msgspec.structs.replace(_config(1, share), edges=[ConfigEdge(edge=1, tail=1, head=2, d_star_m=2.0, mu=MuComponents())])
    out = control.compute_command(cfg, _state(1, 0.0), {2: _state(2, 8.1, vel=(6.0, 0.0, 0.0))}, NOW_NS, T0_NS)
    assert out.holding and out.hold_reason == "separation: neighbour 2 at 8.10 m, 7.86 m in 0.04 s (limit 8 m)"


def test_the_agent_counts_its_own_command_in_the_prediction():
    # With d* = 2 m the law pulls agent 1 toward its still neighbour at c (d - d*) = 6.2 m/s:
    # from 8.2 m, flying that for the 0.04 s lookahead would reach 7.95 m.
    share = ConfigSafety(min_separation_m=8.0, lookahead_s=0.04)
    cfg = msgspec.structs.replace(_config(1, share), edges=[ConfigEdge(edge=1, tail=1, head=2, d_star_m=2.0, mu=MuComponents())])
    own, other = _state(1, 0.0), _state(2, 8.2)
    out = control.compute_command(cfg, own, {2: other}, NOW_NS, T0_NS)
    assert out.holding and out.hold_reason == "separation: neighbour 2 at 8.20 m, 7.95 m in 0.04 s (limit 8 m)"
    far = control.compute_command(cfg, own, {2: _state(2, 8.4)}, NOW_NS, T0_NS)
    assert not far.holding  # 8.4 - 6.4 * 0.04 = 8.14 m: clear


def test_the_fence_holds_the_agent_before_it_leaves_and_names_the_side():
    # Agent 1's home is at north 3 m: the fence's north limits are in its home frame.
    share = ConfigSafety(north_m=[-5.0, 1.0], east_m=[-20.0, 20.0], floor_m=5.0, ceiling_m=15.0, lookahead_s=0.04)
    # At north 3.98 (local 0.98) the law pulls north toward agent 2 at 20 m (6 m/s): 1.22 in 0.04 s.
    out = _tick(share, _state(1, 3.98, home=(3.0, 0.0)), _state(2, 20.0))
    assert out.holding and out.hold_reason == "geofence: north = 1.22 m above the box's north limit 1 m in 0.04 s"
    out = _tick(share, _state(1, 4.5, home=(3.0, 0.0)), _state(2, 20.0))
    assert out.hold_reason == "geofence: north = 1.50 m above the box's north limit 1 m"
    assert not _tick(share, _state(1, 0.0, home=(3.0, 0.0)), _state(2, 20.0)).holding
    low = ConfigSafety(floor_m=12.0, lookahead_s=0.04)  # flying at 10 m
    assert _tick(low, _state(1, 0.0), _state(2, 10.0)).hold_reason.startswith("geofence: altitude 10.00 m below the floor 12 m")
    ring = ConfigSafety(centre_ned_m=[0.0, 0.0], radius_m=5.0, lookahead_s=0.04)
    assert _tick(ring, _state(1, 0.0, 6.0), _state(2, 0.0, 16.0)).hold_reason == (
        "geofence: 6.00 m from the centre, beyond the radius 5 m"
    )


def test_a_guard_hold_replays_exactly():
    share = ConfigSafety(min_separation_m=8.0, lookahead_s=0.04)
    own, other = _state(1, 0.0), _state(2, 8.05, vel=(-5.0, 0.0, 0.0))
    cfg = _config(1, share)
    out = control.compute_command(cfg, own, {2: other}, NOW_NS, T0_NS)
    from swarm.messages import LoopTiming

    report = ControlReport(
        agent_id=1, seq=1, stamp_ns=NOW_NS, t_s=out.t_s, config_id=1, own_state=out.own_input,
        neighbours=out.neighbour_inputs, command_body_m_s=list(out.command_body_m_s), holding=True,
        hold_reason=out.hold_reason, timing=LoopTiming(period_s=0.02, jitter_s=0.0, compute_s=0.0, data_age_s=0.0),
    )
    states = {(1, 1): own, (2, 1): other}
    again = control.replay_command(cfg, report, lambda ref: states.get((ref.agent_id, ref.seq)), T0_NS)
    assert again.hold_reason == out.hold_reason and np.array_equal(again.command_body_m_s, out.command_body_m_s)


# --- the plant's and the report's counts ------------------------------------------------------


def test_the_plant_counts_pairs_and_fence_violations_in_its_truth():
    from sitl_plant.safety import SafetyWatch

    s = safety.Safety(min_separation_m=8.0, lookahead_s=0.04, geofence=safety.Geofence(floor_m=5.0, radius_m=30.0, centre_m=(0.0, 0.0)))
    watch = SafetyWatch(s, duration_s=10.0)
    pos = np.array([[0.0, 0.0, -10.0], [9.0, 0.0, -10.0], [0.0, 9.0, -10.0]])
    watch.observe(None, pos)  # before the start: not the mission
    watch.observe(-1.0, pos)
    watch.observe(1.0, pos)
    close = np.array([[0.0, 0.0, -10.0], [0.0, 7.0, -10.0], [0.0, 9.0, -4.0]])  # 1-2: 7 m, 2-3: 6.3 m; 3 below the floor
    watch.observe(2.0, close)
    watch.observe(11.0, close)  # after the mission
    st = watch.status()
    assert st["frames"] == 2 and st["separation_violation_frames"] == 1
    assert st["separation_violation_pairs"] == {"1-2": 1, "2-3": 1}
    assert st["fence_violation_frames"] == 1 and st["fence_violation_vehicles"] == {"3": 1}
    assert st["first_violation_t"] == 2.0
    assert st["closest"]["pair"] == [2, 3] and st["closest"]["t"] == 2.0


# --- a whole run, in lockstep ------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.lockstep
def test_neighbours_pushed_together_by_the_convergence_hold_before_the_limit(tmp_path):
    out = tmp_path / "guard"
    base = free_port_base(8)
    argv = [
        PY, "-m", "swarm", "run", str(GUARD), "--lockstep", "--out", str(out), "--fleet", new_fleet("sg"),
        "--agent-port-base", str(base), "--plant-port-base", str(base + 4),
    ]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    report = json.loads((out / "report.json").read_text())
    sec = report["safety"]
    assert sec is not None, proc.stderr[-3000:]
    # From the truth: nobody closer than 8 m, nobody outside the fence.
    assert sec["limit_m"] == 8.0 and sec["separation_violation_frames"] == 0, sec
    assert sec["min_separation_m"] >= 8.0 and sec["fence_violation_frames"] == 0, sec
    # The guard did it: agents 2 and 3 (and 1 and 4) held, saying why.
    reasons: dict[int, list[str]] = {}
    for topic, _log, _pub, data in iter_messages(out / "run.mcap"):
        if topic.endswith("/control"):
            r = decode(data, ControlReport)
            if r.holding and r.hold_reason.startswith("separation"):
                reasons.setdefault(r.agent_id, []).append(r.hold_reason)
    assert {2, 3} <= set(reasons), reasons
    assert any("neighbour 3" in x for x in reasons[2]) and any("neighbour 2" in x for x in reasons[3])
    plant = (out / "logs" / "plant.log").read_text()
    status = json.loads(plant.rsplit("PLANT_STATUS ", 1)[1].splitlines()[0])
    assert status["safety"]["separation_violation_frames"] == 0 and status["safety"]["fence_violation_frames"] == 0
    assert status["safety"]["closest"]["m"] >= 8.0
    assert Path(out / "run.mcap").is_file()
