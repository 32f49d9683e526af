"""swarm/control.py: the pure per-tick step (frames, extrapolation, staleness, clipping, replay)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from swarm import geo
from swarm.formation import control, law, scaling
from swarm.messages import (
    AgentConfig,
    AgentState,
    ConfigEdge,
    ConfigSafety,
    ControlReport,
    LoopTiming,
    MuComponents,
    ScalingConstantRate,
    ScalingSine,
    decode,
    encode,
)

ORIGIN = geo.Geodetic(47.397742, 8.545594, 488.0)
EDGES = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]  # the paper's square (tail, head)
P_STAR = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
MU = np.array([0.3, -0.7, 0.2, 1.1, -0.4])
MU_TILDE = np.array([-0.5, 0.6, 0.9, -0.2, 0.8])
T0_NS = 1_700_000_000_000_000_000
NOW_NS = T0_NS + 3_000_000_000
ALT_M = 10.0
GEO_ATOL = 2e-3  # m/s: see test_matches_the_formation_law_in_a_common_frame


def make_config(agent_id: int, *, dims: int = 2, scaling_spec=None, **kw) -> AgentConfig:
    d_star = np.linalg.norm(P_STAR[[t - 1 for t, _ in EDGES]] - P_STAR[[h - 1 for _, h in EDGES]], axis=1)
    edges = []
    for k, (tail, head) in enumerate(EDGES):
        if agent_id not in (tail, head):
            continue
        mine = MU[k] if tail == agent_id else MU_TILDE[k]
        edges.append(
            ConfigEdge(
                edge=k + 1, tail=tail, head=head, d_star_m=float(d_star[k]),
                mu=MuComponents(rotation=float(mine)),
            )
        )
    return AgentConfig(
        fleet="unit", agent_id=agent_id, config_id=7, dims=dims, edges=edges, gain=5.0,
        altitude_m=ALT_M, **({"scaling": scaling_spec} if scaling_spec else {}), **kw,
    )


def make_state(agent_id: int, ned_m, yaw_rad: float = 0.0, vel=(0.0, 0.0, 0.0), stamp_ns: int = NOW_NS,
               home_ned_m=(0.0, 0.0, 0.0), seq: int = 1) -> AgentState:
    ned = np.asarray(ned_m, dtype=float)
    g = geo.ned_to_geodetic(ORIGIN, ned)
    local = ned - np.asarray(home_ned_m, dtype=float)
    return AgentState(
        agent_id=agent_id, seq=seq, stamp_ns=stamp_ns, lat_deg=float(g.lat_deg), lon_deg=float(g.lon_deg),
        alt_m=float(g.alt_m), velocity_ned_m_s=[float(v) for v in vel], yaw_rad=float(yaw_rad),
        position_local_ned_m=[float(x) for x in local],
    )


def world(positions_ne, yaws, vels=None, stamps=None) -> dict[int, AgentState]:
    out = {}
    for i, (pne, yaw) in enumerate(zip(positions_ne, yaws, strict=True)):
        v = (0.0, 0.0, 0.0) if vels is None else (*vels[i], 0.0)
        out[i + 1] = make_state(i + 1, [pne[0], pne[1], -ALT_M], yaw, v, NOW_NS if stamps is None else stamps[i])
    return out


def command_ned(agent_id: int, states: dict[int, AgentState], **kw) -> np.ndarray:
    cfg = make_config(agent_id, **kw)
    out = control.compute_command(cfg, states[agent_id], states, NOW_NS, T0_NS)
    assert not out.holding, out.hold_reason
    return control.ned_from_body(out.command_body_m_s, states[agent_id].yaw_rad)


rng = np.random.default_rng(4)
P_NOW = P_STAR + rng.uniform(-3, 3, P_STAR.shape)


def test_matches_the_formation_law_in_a_common_frame():
    states = world(P_NOW, [0.0] * 4)
    d = np.linalg.norm(P_STAR[[t - 1 for t, _ in EDGES]] - P_STAR[[h - 1 for _, h in EDGES]], axis=1)
    want = law.formation_velocities(P_NOW, np.array(EDGES) - 1, d, MU, MU_TILDE, 5.0)
    for i in range(1, 5):
        got = command_ned(i, states)
        # Flat-earth scale differences (tangent plane at the edge midpoint vs the origin) are
        # ~1e-6 relative: ~1e-5 m on these distances, times the gain.
        np.testing.assert_allclose(got[:2], want[i - 1], atol=GEO_ATOL)


def test_own_heading_rotates_the_body_command_only():
    base = world(P_NOW, [0.0] * 4)
    turned = dict(base)
    turned[2] = make_state(2, [P_NOW[1][0], P_NOW[1][1], -ALT_M], yaw_rad=1.1)
    cfg = make_config(2)
    a = control.compute_command(cfg, base[2], base, NOW_NS, T0_NS).command_body_m_s
    b = control.compute_command(cfg, turned[2], turned, NOW_NS, T0_NS).command_body_m_s
    np.testing.assert_allclose(control.ned_from_body(b, 1.1), a, atol=1e-9)
    assert not np.allclose(a[:2], b[:2])


@pytest.mark.parametrize("theta", [0.7, -2.4, math.pi])
def test_rotating_every_state_and_heading_gives_the_rotated_command(theta):
    yaws = rng.uniform(-math.pi, math.pi, 4)
    vels = rng.uniform(-2, 2, (4, 2))
    stamps = [NOW_NS - k * 7_000_000 for k in range(4)]
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    pivot = np.array([6.0, -4.0])
    p_rot = (P_NOW - pivot) @ rot.T + pivot
    a = world(P_NOW, yaws, vels, stamps)
    b = world(p_rot, yaws + theta, vels @ rot.T, stamps)
    for i in range(1, 5):
        cfg = make_config(i)
        out_a = control.compute_command(cfg, a[i], a, NOW_NS, T0_NS)
        out_b = control.compute_command(cfg, b[i], b, NOW_NS, T0_NS)
        # Same body command (the law never sees a common frame) ...
        np.testing.assert_allclose(out_b.command_body_m_s, out_a.command_body_m_s, atol=GEO_ATOL)
        # ... so the world command is the rotated one.
        ned_a = control.ned_from_body(out_a.command_body_m_s, a[i].yaw_rad)
        ned_b = control.ned_from_body(out_b.command_body_m_s, b[i].yaw_rad)
        np.testing.assert_allclose(ned_b[:2], rot @ ned_a[:2], atol=GEO_ATOL)


def test_extrapolation_to_the_control_instant():
    vels = np.array([[3.0, -1.0], [0.0, 2.5], [-4.0, 0.0], [1.0, 1.0]])
    age_ns = 20_000_000
    old = world(P_NOW, [0.3] * 4, vels, [NOW_NS - age_ns] * 4)
    fresh = world(P_NOW + vels * age_ns / 1e9, [0.3] * 4, vels)
    for i in range(1, 5):
        cfg = make_config(i)
        got = control.compute_command(cfg, old[i], old, NOW_NS, T0_NS)
        want = control.compute_command(cfg, fresh[i], fresh, NOW_NS, T0_NS)
        np.testing.assert_allclose(got.command_body_m_s[:2], want.command_body_m_s[:2], atol=GEO_ATOL)
        assert got.data_age_s == pytest.approx(0.02)
        raw = control.compute_command(make_config(i, extrapolate=False), old[i], old, NOW_NS, T0_NS)
        assert np.linalg.norm(np.subtract(raw.command_body_m_s[:2], want.command_body_m_s[:2])) > 1e-3


def test_relative_vector_is_antisymmetric_and_3d_uses_altitude():
    a = make_state(1, [3.0, 4.0, -12.0])
    b = make_state(2, [0.0, 0.0, -10.0])
    z = control.relative_ned_m(a, b, NOW_NS)
    np.testing.assert_allclose(z, [3.0, 4.0, -2.0], atol=1e-4)  # a is 2 m higher: down is -2
    np.testing.assert_array_equal(control.relative_ned_m(b, a, NOW_NS), -z)


def test_3d_command_has_a_vertical_law_component():
    # A tetrahedron-free check: agent 1 with one neighbour straight above at the wrong distance.
    cfg = AgentConfig(
        fleet="unit", agent_id=1, config_id=1, dims=3, gain=2.0,
        edges=[ConfigEdge(edge=1, tail=1, head=2, d_star_m=5.0, mu=MuComponents())],
    )
    own = make_state(1, [0.0, 0.0, -10.0])
    above = make_state(2, [0.0, 0.0, -13.0])  # 3 m above: too close, agent 1 must go down
    out = control.compute_command(cfg, own, {2: above}, NOW_NS, T0_NS)
    # z = p1 - p2 = (0, 0, +3) down; e = 3 - 5 = -2; u = -c e zhat = +4 down.
    np.testing.assert_allclose(out.command_body_m_s, [0.0, 0.0, 4.0], atol=1e-6)


def test_stale_missing_and_dead_neighbours_make_it_hold():
    states = world(P_NOW, [0.2] * 4)
    cfg = make_config(1)
    timeout_ns = int(cfg.neighbour_timeout_s * 1e9)
    old = dict(states)
    old[3] = make_state(3, [P_NOW[2][0], P_NOW[2][1], -ALT_M], stamp_ns=NOW_NS - timeout_ns - 1_000_000)
    out = control.compute_command(cfg, old[1], old, NOW_NS, T0_NS)
    assert out.holding and out.stale_neighbours == [3]
    assert "neighbour 3 stale" in out.hold_reason
    assert list(out.command_body_m_s[:2]) == [0.0, 0.0] and out.edges == []

    missing = {k: v for k, v in states.items() if k != 4}
    out = control.compute_command(cfg, missing[1], missing, NOW_NS, T0_NS)
    assert out.holding and out.stale_neighbours == [4] and "no state from neighbour 4" in out.hold_reason

    out = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS, not_alive=[2])
    assert out.holding and out.stale_neighbours == [2] and "neighbour 2 not alive" in out.hold_reason

    out = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS, hold_reason=control.COMMANDED_HOLD)
    assert out.holding and out.hold_reason == control.COMMANDED_HOLD and out.stale_neighbours == []

    # A non-neighbour's staleness does not matter (agent 2 neighbours 1 and 3 only).
    cfg2 = make_config(2)
    old4 = dict(states)
    old4[4] = make_state(4, [0, 0, -ALT_M], stamp_ns=NOW_NS - 10 * timeout_ns)
    assert not control.compute_command(cfg2, old4[2], old4, NOW_NS, T0_NS).holding

    # Fresh again: resumes by itself.
    assert not control.compute_command(cfg, states[1], states, NOW_NS, T0_NS).holding


def test_holding_keeps_the_altitude_in_2d_and_stops_in_3d():
    cfg = make_config(1)
    low = make_state(1, [0.0, 0.0, -6.0])  # 4 m below the 10 m altitude
    out = control.compute_command(cfg, low, {}, NOW_NS, T0_NS)
    assert out.holding
    expect = max(-control.MAX_CLIMB_M_S, -control.ALTITUDE_GAIN_PER_S * 4.0)
    assert list(out.command_body_m_s) == [0.0, 0.0, expect]
    assert out.command_body_m_s[2] < 0  # climbing is negative down
    cfg3 = make_config(1, dims=3)
    assert list(control.compute_command(cfg3, low, {}, NOW_NS, T0_NS).command_body_m_s) == [0, 0, 0]


def test_a_fleet_pause_coasts_with_the_given_velocity_only_when_nothing_else_holds_it():
    states = world(P_NOW, [0.2] * 4)
    cfg = make_config(1)
    pause = f"{control.FLEET_PAUSE}: agent 1: neighbours [2] stale or lost"
    coast = [1.5, -0.5, 0.3]
    out = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS, not_alive=[2], hold_reason=pause,
                                  coast_body_m_s=coast)
    held = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS, not_alive=[2], hold_reason=pause)
    # 2D: the coast's horizontal velocity, the hold's altitude loop; still a hold (the pause's).
    assert out.holding and out.hold_reason.endswith(control.COASTING) and out.stale_neighbours == [2]
    assert list(out.command_body_m_s) == [1.5, -0.5, held.command_body_m_s[2]]
    cfg3 = make_config(1, dims=3)
    out3 = control.compute_command(cfg3, states[1], states, NOW_NS, T0_NS, hold_reason=pause, coast_body_m_s=coast)
    assert list(out3.command_body_m_s) == coast
    # Not on a ground hold, nor with its own state stale, nor under a safety guard.
    ground = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS, hold_reason=control.COMMANDED_HOLD,
                                     coast_body_m_s=coast)
    assert list(ground.command_body_m_s[:2]) == [0.0, 0.0]
    stale_own = make_state(1, [P_NOW[0][0], P_NOW[0][1], -ALT_M], stamp_ns=NOW_NS - 10**9)
    out = control.compute_command(cfg, stale_own, states, NOW_NS, T0_NS, hold_reason=pause, coast_body_m_s=coast)
    assert list(out.command_body_m_s[:2]) == [0.0, 0.0]
    guarded = msgspec.structs.replace(cfg, safety=ConfigSafety(min_separation_m=1.0))
    out = control.compute_command(guarded, states[1], states, NOW_NS, T0_NS, hold_reason=pause, coast_body_m_s=coast)
    assert list(out.command_body_m_s[:2]) == [0.0, 0.0]


def test_altitude_loop_uses_local_height_above_home():
    cfg = make_config(1)
    # Home 30 m below the world origin's altitude: local down -10 is exactly on the target.
    at = make_state(1, [0.0, 0.0, 20.0], home_ned_m=(0.0, 0.0, 30.0))
    assert control.altitude_command_down_m_s(cfg, at, NOW_NS) == 0.0
    high = make_state(1, [0.0, 0.0, 19.0], home_ned_m=(0.0, 0.0, 30.0))
    assert control.altitude_command_down_m_s(cfg, high, NOW_NS) == pytest.approx(control.ALTITUDE_GAIN_PER_S)


def test_command_is_clipped_to_max_speed():
    far = P_NOW.copy()
    far[1] += [60.0, 0.0]
    states = world(far, [0.0] * 4)
    cfg = make_config(1, max_speed_m_s=2.0)
    out = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS)
    assert out.clipped
    assert np.linalg.norm(out.command_body_m_s[:2]) == pytest.approx(2.0)
    assert np.linalg.norm(out.law_body_m_s) > 2.0
    np.testing.assert_allclose(
        np.asarray(out.command_body_m_s[:2]) / 2.0, np.asarray(out.law_body_m_s) / np.linalg.norm(out.law_body_m_s)
    )


def test_scaling_sets_distances_and_mu():
    spec = ScalingSine(amplitude=0.26667, omega=1.5)
    cfg = make_config(1, scaling_spec=spec, scale_compensated_rotation=True)
    states = world(P_NOW, [0.0] * 4)
    t = (NOW_NS - T0_NS) / 1e9
    out = control.compute_command(cfg, states[1], states, NOW_NS, T0_NS)
    s = scaling.s_of_t(spec, t)
    for rep, e in zip(out.edges, cfg.edges, strict=True):
        assert rep.desired_m == pytest.approx((1 + s) * e.d_star_m)
        assert rep.mu == pytest.approx((1 + s) * e.mu.rotation)  # compensated rotation
        assert rep.error_m == pytest.approx(rep.measured_m - rep.desired_m)


def test_check_config_names_what_is_wrong():
    ok = make_config(1)
    assert control.check_config(ok, fleet="unit", agent_id=1) == ""
    bad_edge = make_config(1)
    bad_edge.edges.append(ConfigEdge(edge=3, tail=2, head=4, d_star_m=15.0, mu=MuComponents()))
    assert control.check_config(bad_edge, fleet="unit", agent_id=1) == "edge 3 (2->4) is not incident to agent 1"
    assert "sent to agent 2" in control.check_config(ok, fleet="unit", agent_id=2)
    assert "fleet" in control.check_config(ok, fleet="other", agent_id=1)
    dup = make_config(1)
    dup.edges.append(ConfigEdge(edge=9, tail=2, head=1, d_star_m=15.0, mu=MuComponents()))
    assert "both join agents" in control.check_config(dup, fleet="unit", agent_id=1)
    shrink = make_config(1, scaling_spec=ScalingConstantRate(rate=-0.01))
    reason = control.check_config(shrink, fleet="unit", agent_id=1)
    assert reason.startswith("scaling:") and "non-positive" in reason
    breathe = make_config(1, scaling_spec=ScalingSine(amplitude=1.2, omega=1.0))
    assert "non-positive" in control.check_config(breathe, fleet="unit", agent_id=1)
    inf_mu = make_config(1)
    inf_mu.edges[0].mu.translation = math.inf
    assert "mu.translation = inf" in control.check_config(inf_mu, fleet="unit", agent_id=1)
    empty = make_config(1)
    empty.edges.clear()
    assert "no edges" in control.check_config(empty, fleet="unit", agent_id=1)


def test_replay_reproduces_the_command_exactly_from_wire_messages():
    vels = rng.uniform(-3, 3, (4, 2))
    stamps = [NOW_NS - k * 3_333_333 for k in range(4)]
    states = world(P_NOW, rng.uniform(-3, 3, 4), vels, stamps)
    cfg = make_config(3, scaling_spec=ScalingSine(amplitude=0.26667, omega=1.5))
    for not_alive, hold in (((), ""), ((4,), ""), ((), control.COMMANDED_HOLD)):
        out = control.compute_command(cfg, states[3], states, NOW_NS, T0_NS, not_alive=not_alive, hold_reason=hold)
        report = ControlReport(
            agent_id=3, seq=5, stamp_ns=NOW_NS, t_s=out.t_s, config_id=cfg.config_id,
            own_state=out.own_input, neighbours=out.neighbour_inputs, edges=out.edges,
            command_body_m_s=[float(x) for x in out.command_body_m_s], holding=out.holding,
            hold_reason=out.hold_reason, stale_neighbours=out.stale_neighbours,
            timing=LoopTiming(period_s=0.02, jitter_s=0.0, compute_s=1e-4, data_age_s=out.data_age_s),
        )
        wire_report = decode(encode(report), ControlReport)
        recorded = {(s.agent_id, s.seq, s.stamp_ns): decode(encode(s), AgentState) for s in states.values()}
        again = control.replay_command(
            decode(encode(cfg), AgentConfig), wire_report,
            lambda ref, rec=recorded: rec.get((ref.agent_id, ref.seq, ref.stamp_ns)), T0_NS,
        )
        assert list(again.command_body_m_s) == wire_report.command_body_m_s
        assert again.holding == wire_report.holding


def test_unusable_states_hold_and_never_raise():
    states = world(P_NOW, [0.0] * 4)
    cfg = make_config(1)
    short = msgspec.structs.replace(states[2], velocity_ned_m_s=[1.0, 2.0])
    out = control.compute_command(cfg, states[1], {**states, 2: short}, NOW_NS, T0_NS)
    assert out.holding and out.stale_neighbours == [2] and "velocity_ned_m_s has 2" in out.hold_reason
    huge = msgspec.structs.replace(states[3], lat_deg=1e300)
    out = control.compute_command(cfg, states[1], {**states, 3: huge}, NOW_NS, T0_NS)
    assert out.holding and out.stale_neighbours == [3] and "out of range" in out.hold_reason
    same = msgspec.structs.replace(states[4], lat_deg=states[1].lat_deg, lon_deg=states[1].lon_deg)
    out = control.compute_command(cfg, states[1], {**states, 4: same}, NOW_NS, T0_NS)
    assert out.holding and "coincide" in out.hold_reason
    bad_own = msgspec.structs.replace(states[1], yaw_rad=math.inf)
    out = control.compute_command(cfg, bad_own, states, NOW_NS, T0_NS)
    assert out.holding and "own state unusable" in out.hold_reason
    assert list(out.command_body_m_s) == [0.0, 0.0, 0.0]
