"""Re-formation when an agent is lost (issue 16, fourth bullet): a scenario's [recovery], the
survivors' framework, their new shares, and whole lockstep runs where agent 3 of six is killed.

Fast: [recovery] validation naming the key and the value; the survivors' framework (the
original edges among them plus the fewest, shortest edges that make it minimally rigid);
each survivor's share as a phase the agent accepts in flight, and the motion it produces.
Slow (real processes, lockstep sim time, MCAP read back): the bundled 2D and 3D scenarios,
agent 3 killed at 10 s and not restarted, judged on the plant's truth over the last 8 s.
"""

from __future__ import annotations

import itertools
import json

import msgspec
import numpy as np
import pytest
from support import REPO, RunResult, lockstep_swarm_run

from swarm.commands.faults import EXIT_DIED
from swarm.errors import RigidityError, ScenarioError
from swarm.formation import law, phase_law
from swarm.formation.design import design_formation, rigid_motion_velocities
from swarm.formation.plan import make_agent_configs
from swarm.formation.recovery import (
    Recovery,
    added_edge_id,
    reform_configs,
    survivor_framework,
)
from swarm.formation.rigidity import check_rigidity, minimal_edge_count
from swarm.formation.scenario import bundled, load_scenario, parse_scenario
from swarm.messages import ControlReport, FleetEvent, TruthFrame, decode
from swarm.net import keys
from swarm.recording.mcap_io import iter_messages

NS = 1_000_000_000
HEXAGON = bundled("hexagon_reform").read_text()
BASE = HEXAGON.split("\n[recovery]\n")[0]
PAPER = (REPO / "scenarios" / "paper_square.toml").read_text()
KITE = """
name = "kite"
duration_s = 10.0
[formation]
positions = [[0, 0], [10, 0], [20, 0], [10, 10]]
edges = [[1, 2], [2, 3], [1, 4], [2, 4], [3, 4]]
gain = 5.0
[motion]
angular_velocity = 0.1
"""


def _with_recovery(body: str, base: str = BASE) -> str:
    return base + "\n[recovery]\n" + body


# --- validation (fast) ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (_with_recovery('on_agent_lost = "retry"\n'), "recovery.on_agent_lost = 'retry': expected one of pause, reform"),
        (_with_recovery("on_agent_lost = 3\n"), "recovery.on_agent_lost: expected `str`"),
        (_with_recovery("lost_after_s = 0.0\n"), "recovery.lost_after_s = 0: must be > 0"),
        (_with_recovery("lost_after_s = -2.5\n"), "recovery.lost_after_s = -2.5: must be > 0"),
        (_with_recovery("lost_after_s = nan\n"), "recovery.lost_after_s = nan: not a finite number"),
        (_with_recovery('lost_after_s = "soon"\n'), "recovery.lost_after_s: expected `float`"),
        (_with_recovery("after_s = 3.0\n"), "recovery.after_s: unknown key"),
        (BASE.replace("duration_s = 21.0", "duration_s = 21.0\nrecovery = 3"), "recovery: expected `object | null`, got `int`"),
        # The loss of agent 4 leaves three collinear agents: no rigid framework of them exists.
        (_with_recovery('on_agent_lost = "reform"\n', KITE), 'recovery.on_agent_lost = "reform": without agent 4'
         " the survivors cannot fly a rigid formation: agents 1, 2, 3: no framework of them is rigid"),
        (_with_recovery('on_agent_lost = "reform"\n', BASE + "\n[[phases]]\nat_s = 5.0\n[phases.motion]\nvelocity = [0.5, 0.0]\n"),
         'recovery.on_agent_lost = "reform": not supported with [[phases]] yet'),
    ],
)
def test_bad_recovery_is_refused_naming_key_and_value(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text)
    assert message in str(err.value), str(err.value)


def test_recovery_defaults_and_good_values() -> None:
    assert parse_scenario(BASE).recovery is None  # no [recovery]: today's behaviour ("pause")
    assert parse_scenario(_with_recovery("")).recovery == Recovery("pause", 3.0)
    got = parse_scenario(_with_recovery('on_agent_lost = "reform"\nlost_after_s = 2\n')).recovery
    assert got == Recovery("reform", 2.0) and got.reform
    names = ("hexagon_reform", "octahedron_reform_3d", "octahedron_rejoin_3d")
    hexagon, octahedron, rejoin = (load_scenario(bundled(n)) for n in names)
    assert hexagon.recovery == octahedron.recovery == rejoin.recovery == Recovery("reform", 1.0)
    assert [(f.at_s, f.agent, f.action) for f in hexagon.faults] == [(10.0, 3, "kill")]
    assert [(f.at_s, f.agent, f.action) for f in octahedron.faults] == [(10.0, 3, "kill")]
    assert [(f.at_s, f.agent, f.action) for f in rejoin.faults] == [(2.0, 6, "stop"), (4.0, 6, "cont"), (10.0, 3, "kill")]
    # The 3D run of the tests (octahedron_rejoin_3d) is the acceptance scenario plus agent 6's
    # loss and return: everything else is the same.
    for field in ("positions_m", "edges", "initial_positions_m", "headings_rad"):
        np.testing.assert_array_equal(getattr(octahedron, field), getattr(rejoin, field))
    for field in ("gain", "velocity_m_s", "angular_velocity_rad_s", "scaling", "compensate_rotation",
                  "duration_s", "rate_hz", "altitude_m", "neighbour_timeout_s"):
        assert np.all(getattr(octahedron, field) == getattr(rejoin, field)), field


def test_swarm_run_refuses_a_bad_recovery_before_anything_starts(tmp_path) -> None:
    import subprocess

    from support import PY

    path = tmp_path / "bad.toml"
    path.write_text(_with_recovery('on_agent_lost = "regroup"\n'))
    proc = subprocess.run([PY, "-m", "swarm", "run", str(path), "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode != 0
    assert "recovery.on_agent_lost = 'regroup'" in proc.stderr, proc.stderr
    assert not (tmp_path / "run" / "logs" / "plant.log").exists()


# --- the survivors' framework (fast) ------------------------------------------------------------


def _pairs(sub) -> list[tuple[int, int]]:
    return [(a + 1, b + 1) for a, b in sub.added]


def test_hexagon_without_agent_3_gets_the_two_shortest_edges_that_make_it_minimally_rigid() -> None:
    sc = load_scenario(bundled("hexagon_reform"))
    survivors = [0, 1, 3, 4, 5]
    sub = survivor_framework(sc.positions_m, sc.edges, survivors)
    # Kept: every original edge among the survivors, in order (1-2, 4-5, 5-6, 6-1, 1-4).
    assert sub.kept == (0, 3, 4, 5, 8)
    # Added: 4-6 (18 m) then 2-4 (18.36 m; 1-5 and 2-6 tie with it, 2-4 sorts first).
    assert _pairs(sub) == [(4, 6), (2, 4)]
    local, _ = sub.local()
    report = check_rigidity(sc.positions_m[survivors], local)
    assert report.ok and report.infinitesimally_rigid and report.minimally_rigid
    assert len(sub.edges) == minimal_edge_count(5, 2) == 7
    # Fewest: the kept edges have rank 5 of the 7 needed, so two edges is the least. Shortest:
    # 4-6 (18 m) is the shortest pair not joined yet; 1-5 and 2-4 tie next (sqrt(337) m), but
    # with 4-6 the quadrilateral 1-4-5-6 is rigid already, so 1-5 adds nothing and 2-4 is taken.
    where = {x: k for k, x in enumerate(survivors)}
    kept = sc.edges[list(sub.kept)]
    assert check_rigidity(sc.positions_m[survivors], np.vectorize(where.get)(kept)).rank == 5
    free = {(a + 1, b + 1): float(np.linalg.norm(sc.positions_m[a] - sc.positions_m[b]))
            for a, b in itertools.combinations(survivors, 2)
            if [a, b] not in kept.tolist() and [b, a] not in kept.tolist()}
    order = sorted(free, key=lambda p: (free[p], p))
    assert order[:3] == [(4, 6), (1, 5), (2, 4)] and free[(1, 5)] == free[(2, 4)]
    with_46 = np.vstack([kept, [[3, 5]]])
    rank_46 = check_rigidity(sc.positions_m[survivors], np.vectorize(where.get)(with_46)).rank
    rank_15 = check_rigidity(sc.positions_m[survivors], np.vectorize(where.get)(np.vstack([with_46, [[0, 4]]]))).rank
    assert rank_46 == rank_15 == 6


def test_octahedron_without_agent_3_is_a_square_pyramid_plus_its_short_diagonal() -> None:
    sc = load_scenario(bundled("octahedron_reform_3d"))
    sub = survivor_framework(sc.positions_m, sc.edges, [0, 1, 3, 4, 5])
    assert len(sub.kept) == 8 and _pairs(sub) == [(5, 6)]  # 5-6 (9.5 m) is shorter than 1-2 (17 m)
    local, _ = sub.local()
    report = check_rigidity(sc.positions_m[[0, 1, 3, 4, 5]], local)
    assert report.ok and report.minimally_rigid and len(sub.edges) == minimal_edge_count(5, 3)


def test_a_framework_that_stays_rigid_gets_no_edge_and_all_members_give_back_the_scenario() -> None:
    sc = parse_scenario(PAPER)
    # Without agent 2 the square keeps the triangle 1-3-4: nothing to add.
    sub = survivor_framework(sc.positions_m, sc.edges, [0, 2, 3])
    assert sub.kept == (2, 3, 4) and sub.added == ()
    # Without agent 1 only 2-3 and 4-3 remain: 2-4 (the other diagonal) is the one edge.
    assert _pairs(survivor_framework(sc.positions_m, sc.edges, [1, 2, 3])) == [(2, 4)]
    full = survivor_framework(sc.positions_m, sc.edges, range(4))
    assert full.kept == tuple(range(5)) and full.added == ()
    np.testing.assert_array_equal(full.edges, sc.edges)


def test_survivors_that_cannot_be_rigid_are_refused_naming_them() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [10.0, 10.0]])
    edges = np.array([[0, 1], [1, 2], [0, 3], [1, 3], [2, 3]])
    with pytest.raises(RigidityError, match="agents 1, 2, 3: no framework of them is rigid.*collinear"):
        survivor_framework(line, edges, [0, 1, 2])
    with pytest.raises(RigidityError, match="fewer than two agents"):
        survivor_framework(line, edges, [3])


@pytest.mark.parametrize(("n", "dims", "seed"), [(6, 2, 0), (9, 2, 1), (6, 3, 0), (8, 3, 1)])
def test_any_single_loss_of_a_minimally_rigid_framework_is_completed_with_exactly_its_rank_deficit(n, dims, seed) -> None:
    from swarm.formation.graph import henneberg_framework
    from swarm.formation.rigidity import required_rank

    fw = henneberg_framework(n, dims, seed)
    for lost in range(n):
        members = [a for a in range(n) if a != lost]
        sub = survivor_framework(fw.positions_m, fw.edges, members)
        where = {a: k for k, a in enumerate(members)}
        shape = fw.positions_m[members]
        kept = np.array([[where[i], where[j]] for i, j in fw.edges[list(sub.kept)].tolist()], dtype=int).reshape(-1, 2)
        deficit = required_rank(n - 1, dims) - (check_rigidity(shape, kept).rank if len(kept) else 0)
        assert len(sub.added) == deficit, (lost, sub.added)
        local, _ = sub.local()
        report = check_rigidity(shape, local)
        assert report.ok and report.minimally_rigid, (lost, report.problems)
        # Shortest first: an added pair is never longer than a skipped pair that was free
        # before it and would have raised the rank then (checked on the first added pair).
        if sub.added:
            a, b = sub.added[0]
            first = np.linalg.norm(fw.positions_m[a] - fw.positions_m[b])
            joined = {frozenset(map(int, e)) for e in fw.edges[list(sub.kept)].tolist()}
            for x, y in itertools.combinations(members, 2):
                if frozenset((x, y)) in joined or np.linalg.norm(fw.positions_m[x] - fw.positions_m[y]) >= first:
                    continue
                trial = np.vstack([kept, [[where[x], where[y]]]])
                assert check_rigidity(shape, trial).rank == check_rigidity(shape, kept).rank, (lost, x, y)


def test_added_edge_ids_are_distinct_and_after_the_scenarios() -> None:
    n, e = 6, 9
    ids = [added_edge_id(n, e, a, b) for a, b in itertools.combinations(range(n), 2)]
    assert len(set(ids)) == len(ids) == 15 and min(ids) == e + 1 and max(ids) == e + 15
    assert added_edge_id(n, e, 4, 2) == added_edge_id(n, e, 2, 4)


# --- the survivors' shares (fast) ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["hexagon_reform", "octahedron_reform_3d"])
def test_each_survivors_share_is_a_phase_it_takes_in_flight_and_flies_the_same_motion(name: str) -> None:
    sc = load_scenario(bundled(name))
    design = design_formation(sc)
    configs = make_agent_configs(sc, design, "f", 7)
    members = [1, 2, 4, 5, 6]
    new, sub = reform_configs(sc, design, configs, members, at_s=11.2, config_id=8)
    assert sorted(new) == members
    for aid, cfg in new.items():
        (phase,) = cfg.phases
        assert (phase.phase, phase.at_s, cfg.config_id) == (1, 11.2, 8)
        assert all(3 not in (e.tail, e.head) for e in phase.edges)
        assert phase_law.check_phases(cfg) == ""
        # In flight, the agent takes it up to two control periods before the switch, not later.
        lead = 2.0 / sc.rate_hz
        assert phase_law.update_problem(configs[aid], cfg, 11.2 - 3 * lead / 2, lead) == ""
        assert "too late" in phase_law.update_problem(configs[aid], cfg, 11.2 - lead / 2, lead)
        # Only its own incident edges of the survivors' framework.
        own = {tuple(p) for p in (sub.edges + 1).tolist() if aid in p}
        assert {(e.tail, e.head) for e in phase.edges} == own
    # At the desired shape (any scale) the shares produce the rigid motion of the survivors
    # about their own centroid: the same translation, rotation and scale rate as designed.
    shape = sc.positions_m[[a - 1 for a in members]]
    scale, ds = 1.1, 0.05
    for aid, cfg in new.items():
        (phase,) = cfg.phases
        z = np.array([scale * (sc.positions_m[e.tail - 1] - sc.positions_m[e.head - 1]) for e in phase.edges])
        role = np.array([law.TAIL if e.tail == aid else law.HEAD for e in phase.edges])
        mu = np.array([law.mu_at(e.mu.translation, e.mu.rotation, e.mu.scaling, ds, scale) for e in phase.edges])
        d = np.array([scale * e.d_star_m for e in phase.edges])
        u = law.agent_velocity(z, role, d, mu, phase.gain)
        want = rigid_motion_velocities(shape, None, design.angular_velocity_rad_s) * scale + np.asarray(design.velocity_m_s)
        want = want + ds * (shape - shape.mean(axis=0))
        np.testing.assert_allclose(u, want[members.index(aid)], atol=1e-9)


def test_the_returning_agent_gets_the_full_framework_at_the_next_switch() -> None:
    sc = load_scenario(bundled("hexagon_reform"))
    design = design_formation(sc)
    configs = make_agent_configs(sc, design, "f", 7)
    after_loss, _ = reform_configs(sc, design, configs, [1, 2, 4, 5, 6], at_s=11.2, config_id=8)
    current = {**configs, **after_loss}  # agent 3 kept its own configuration (no phases)
    back, sub = reform_configs(sc, design, current, list(range(1, 7)), at_s=16.0, config_id=9)
    assert sub.added == () and sub.kept == tuple(range(sc.n_edges))
    assert [p.phase for p in back[1].phases] == [1, 2] and [p.phase for p in back[3].phases] == [2]
    for aid, cfg in back.items():
        assert phase_law.check_phases(cfg) == ""
        assert phase_law.update_problem(current[aid], cfg, 15.0, 0.08) == ""
        base_edges = {(e.tail, e.head) for e in cfg.edges}
        assert {(e.tail, e.head) for e in cfg.phases[-1].edges} == base_edges


def test_fleet_events_carry_the_switch() -> None:
    ev = FleetEvent(stamp_ns=5, t_s=11.0, kind="reform", process="ground", action="switch", source="ground",
                    switch_s=11.2, agents=[1, 2], edges=[[1, 2]], added_edges=[], config_id=3)
    assert msgspec.json.decode(msgspec.json.encode(ev), type=FleetEvent) == ev


# --- real runs (slow, lockstep) ------------------------------------------------------------------


def _run(tmp_path_factory: pytest.TempPathFactory, name: str) -> RunResult:
    out = tmp_path_factory.mktemp("reform") / name
    sc = load_scenario(bundled(name))
    run = lockstep_swarm_run(bundled(name), out, sc.duration_s, prefix="rf", agents=sc.n_agents)
    print(run.stdout[-4000:], run.stderr[-3000:])
    return run


@pytest.fixture(scope="module")
def hexagon_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    return _run(tmp_path_factory, "hexagon_reform")


@pytest.fixture(scope="module")
def octahedron_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    return _run(tmp_path_factory, "octahedron_rejoin_3d")


def _events(run: RunResult) -> list[FleetEvent]:
    return [decode(d, FleetEvent) for _t, _l, _p, d in iter_messages(run.mcap, [keys.fleet_events(run.fleet)])]


def _truth(run: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """(mission times (K,), positions (K, 6, 3) by vehicle id) of the mission, from the truth."""
    t, pos = [], []
    for _topic, _log, _pub, data in iter_messages(run.mcap, [keys.plant_truth(run.fleet)]):
        frame = decode(data, TruthFrame)
        if frame.t is None or (t and frame.t <= t[-1]):
            continue
        t.append(frame.t)
        pos.append([v.position for v in sorted(frame.vehicles, key=lambda v: v.id)])
    return np.array(t), np.array(pos)


def _rotation_rate(z: np.ndarray, t: np.ndarray, dims: int) -> float:
    """Mean angular speed (rad/s) of the pair vectors z (K, P, 3): best-fit rotation per step."""
    total = np.zeros(3)
    for k in range(len(t) - 1):
        a, b = z[k], z[k + 1]
        if dims == 2:
            a2, b2 = a[:, :2], b[:, :2]
            total[2] += np.arctan2(np.sum(a2[:, 0] * b2[:, 1] - a2[:, 1] * b2[:, 0]), np.sum(a2 * b2))
            continue
        u, _s, vt = np.linalg.svd(a.T @ b)
        r = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
        angle = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
        if angle > 1e-12:
            total += np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle)) * angle
    return float(np.linalg.norm(total) / (t[-1] - t[0]))


def _check_reform_run(run: RunResult, name: str, expected: list[tuple[str, str, int | None, float]]) -> dict:
    sc = load_scenario(bundled(name))
    # Agent 3 died and did not come back: swarm run names it (exit 3), the others flew on.
    assert run.returncode == EXIT_DIED, run.stderr[-2000:]
    assert "agent3" in run.stderr
    report = json.loads((run.out / "report.json").read_text())
    t0 = report["t0_ns"]
    events = _events(run)
    # The faults at their gates, each loss lost_after_s later and its switch decided at that
    # instant, each return at a gate: all on exact sim instants (in ns from t0).
    seen = sorted((e.stamp_ns - t0, e.kind, e.action, e.agent) for e in events)
    assert seen == sorted((round(at * NS), kind, action, agent) for kind, action, agent, at in expected), seen
    switches = [e for e in events if e.kind == "reform"]
    assert all(e.source == "ground" and e.action == "switch" for e in switches)
    period_ns = round(NS / sc.rate_hz)
    for sw in switches:
        assert round(sw.switch_s * NS) == sw.stamp_ns - t0 + 5 * period_ns  # SWITCH_TICKS after the gate
    # Every member of a switch flies its new phase from the switch tick itself, not a tick earlier.
    controls = [decode(d, ControlReport) for _t, _l, _p, d in
                iter_messages(run.mcap, [f"{keys.fleet_root(run.fleet)}/agent/*/control"])]
    for number, sw in enumerate(switches, start=1):
        switch_ns = t0 + round(sw.switch_s * NS)
        for aid in sw.agents:
            ticks = sorted(c.stamp_ns for c in controls if c.agent_id == aid and c.phase == number)
            assert ticks and ticks[0] == switch_ns, (number, aid, [(t - t0) / NS for t in ticks[:1]])
    switch = switches[-1]
    assert switch.agents == [1, 2, 4, 5, 6]
    switch_ns = t0 + round(switch.switch_s * NS)
    for aid in switch.agents:  # ... and nobody holds for the lost agent after the last one
        assert not any(c.holding for c in controls if c.agent_id == aid and c.stamp_ns > switch_ns)
    # From the truth: over the last 8 s the five keep their sub-shape (every pair's original
    # desired distance, scaled by 1 + s(t)) within 0.05 m and the designed rotation within 2%.
    from swarm.formation import scaling

    t, pos = _truth(run)
    end = sc.duration_s
    window = (t >= end - 8.0) & (t <= end + 1e-9)
    assert t[window][0] == pytest.approx(end - 8.0, abs=0.05) and t[window][-1] == pytest.approx(end, abs=0.05)
    members = [a - 1 for a in switch.agents]
    pairs = list(itertools.combinations(members, 2))
    ia, ib = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
    z = pos[window][:, ia] - pos[window][:, ib]
    scale = np.asarray(scaling.scale_of_t(sc.scaling, t[window]))
    d_star = np.linalg.norm(sc.positions_m[ia] - sc.positions_m[ib], axis=1)
    sub_err = float(np.abs(np.linalg.norm(z, axis=2) - scale[:, None] * d_star).max())
    w_design = float(np.linalg.norm(np.atleast_1d(design_formation(sc).angular_velocity_rad_s)))
    assert sc.compensate_rotation  # the designed rate is then constant: w
    w = _rotation_rate(z, t[window], sc.dims)
    rel = abs(w - w_design) / w_design
    print(f"{name}: sub-shape max |e| {sub_err:.4f} m over t = {t[window][0]:.2f}-{t[window][-1]:.2f} s;"
          f" rotation {w:.5f} rad/s for {w_design:.5f} ({rel * 100:.3f}% off); switch at {switch.switch_s} s,"
          f" added {switch.added_edges}")
    assert sub_err < 0.05
    assert rel < 0.02
    # report.json lists the switch and agrees with the truth.
    rec = report["recovery"]
    assert [(s["ok"], s["agents"], s["switch_s"]) for s in rec["switches"]] == [
        (True, e.agents, e.switch_s) for e in switches
    ]
    held = rec["members_after_last_switch"]
    assert held["sub_shape_max_abs_error_m"] == pytest.approx(sub_err, rel=1e-6, abs=1e-9)
    assert held["angular_velocity_rad_s"]["relative_error"] == pytest.approx(rel, abs=1e-4)
    assert "re-formation at t = 11.000 s: agents 1,2,4,5,6" in run.stdout
    assert (run.out / "formation.png").stat().st_size > 10_000  # the switches are marked in it
    return {"switch": switch, "switches": switches, "sub_err": sub_err, "rel": rel}


@pytest.mark.slow
@pytest.mark.lockstep
def test_hexagon_survivors_reform_after_agent_3_is_killed(hexagon_run: RunResult) -> None:
    got = _check_reform_run(hexagon_run, "hexagon_reform", [
        ("fault", "kill", 3, 10.0), ("exit", "", 3, 10.0), ("lost", "", 3, 11.0), ("reform", "switch", None, 11.0),
    ])
    assert got["switch"].added_edges == [[4, 6], [2, 4]]
    assert len(got["switch"].edges) == 7


@pytest.mark.slow
@pytest.mark.lockstep
def test_octahedron_survivors_reform_after_agent_3_is_killed_3d(octahedron_run: RunResult) -> None:
    # Agent 6 stopped at 2 s is lost at 3 s (the others re-form without it), continued at 4 s it
    # rejoins at the switch REJOIN_AFTER_S later with the full octahedron; then agent 3 is killed.
    got = _check_reform_run(octahedron_run, "octahedron_rejoin_3d", [
        ("fault", "stop", 6, 2.0), ("lost", "", 6, 3.0), ("reform", "switch", None, 3.0),
        ("fault", "cont", 6, 4.0), ("back", "", 6, 6.0), ("reform", "switch", None, 6.0),
        ("fault", "kill", 3, 10.0), ("exit", "", 3, 10.0), ("lost", "", 3, 11.0), ("reform", "switch", None, 11.0),
    ])
    first, back, last = got["switches"]
    assert first.agents == [1, 2, 3, 4, 5] and first.added_edges == [[1, 2]]
    assert back.agents == [1, 2, 3, 4, 5, 6] and back.added_edges == [] and len(back.edges) == 12
    assert last.added_edges == [[5, 6]] and len(last.edges) == 9


def test_with_reform_a_lost_neighbour_does_not_pause_the_fleet():
    """With "reform" every agent's share says a lost neighbour makes only its neighbours hold
    (AgentConfig.pause_for_lost): a fleet-wide pause would stand the mission clock before the
    re-formation's switch, which then never comes. With "pause" (the default) it pauses all."""
    for name, want in (("hexagon_reform", False), ("paper_square", True)):
        sc = load_scenario(bundled(name))
        configs = make_agent_configs(sc, design_formation(sc), "f", 7)
        assert {c.pause_for_lost for c in configs.values()} == {want}, name
