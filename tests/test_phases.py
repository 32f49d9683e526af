"""Missions in phases (issue 17): the scenario's [[phases]], the morph's law, the agents' own
switch on one control tick, and `swarm-ground phase` on a fleet in flight.

Fast: validation errors that name the key, the morph's feed-forward in the one-process
simulator, the agent's in-flight update rule. Slow (real processes, real Zenoh, MCAP read back):
the acceptance mission in lockstep simulated time (raw maxima, no stall rules), and live uploads
refused (not rigid, too late) and accepted on a paced lockstep run.
"""

from __future__ import annotations

import json
import re
import subprocess
import time

import msgspec
import numpy as np
import pytest
from support import (
    PY,
    REPO,
    Procs,
    free_port_base,
    lockstep_swarm_run,
    new_fleet,
    replay_verifies,
    wait_for,
)

from swarm.errors import RigidityError, ScalingError, ScenarioError
from swarm.formation import phase_law
from swarm.formation.design import design_formation
from swarm.formation.plan import make_agent_configs
from swarm.formation.scenario import bundled, load_scenario, parse_scenario
from swarm.formation.sim import simulate
from swarm.net import keys
from swarm.recording.mcap_io import iter_records

SQUARE = bundled("square_phases").read_text()
BASE = SQUARE.split("[[phases]]")[0]


def _with_phase(body: str) -> str:
    return BASE + "\n[[phases]]\n" + body


# --- validation (fast) ----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["square_phases", "rectangle_to_hexagon", "tetrahedron_phases_3d"])
def test_bundled_phased_scenarios_load_and_design(name):
    scenario = load_scenario(bundled(name))
    assert scenario.phases
    configs = make_agent_configs(scenario, design_formation(scenario), "f", 1)
    for cfg in configs.values():
        assert [p.phase for p in cfg.phases] == [p.index for p in scenario.phases]
        assert phase_law.check_phases(cfg) == ""


@pytest.mark.parametrize(
    ("body", "error", "words"),
    [
        ("at_s = 12.0\nmorph_s = 2.0\n[phases.formation]\npositions = [[0, 0], [5, 0], [10, 0], [15, 0]]\n",
         RigidityError, ["phases[0].formation", "not rigid"]),
        ("at_s = 10.01\n[phases.motion]\nvelocity = [0.5, 0.0]\n", ScenarioError, ["phases[0].at_s", "control grid"]),
        ("at_s = 10.0\nmorph_s = 3.0\n[phases.motion]\nvelocity = [0.5, 0.0]\n", ScenarioError,
         ["phases[0].morph_s", "needs a [phases[0].formation]"]),
        ("at_s = 10.0\n[phases.formation]\npositions = [[0, 0], [15, 0], [22, 12], [7, 12]]\n", ScenarioError,
         ["phases[0].morph_s", "not a jump"]),
        ("at_s = 10.0\n[phases.motion]\nspeed = 1.0\n", ScenarioError, ["phases[0].motion.speed", "unknown key"]),
        ("at_s = 40.0\n[phases.motion]\nvelocity = [0.5, 0.0]\n", ScenarioError, ["phases[0].at_s", "duration_s"]),
        ("at_s = 10.0\n[phases.motion]\nvelocity = [0.5, 0.0, 1.0]\n", ScenarioError, ["phases[0].motion.velocity"]),
        ("at_s = 10.0\n[phases.scaling]\nkind = \"constant_rate\"\nrate = -0.2\n", ScalingError,
         ["phases[0].scaling", "non-positive"]),
        ("at_s = 10.0\nmorph_s = 2.0\n[phases.formation]\npositions = [[0, 0], [15, 0], [22, 12], [7, 12]]\ngain = 100.0\n",
         ScenarioError, ["phases[0].formation", "too slow"]),
    ],
)
def test_bad_phases_are_refused_naming_the_key(body, error, words):
    with pytest.raises(error) as info:
        parse_scenario(_with_phase(body))
    for word in words:
        assert word in str(info.value)


def test_the_morph_feed_forward_is_exact_in_continuous_time():
    """The law with the morph's feed-forward: the desired trajectory (spin, translation, the
    morph on the move) is a solution of the closed loop, so the error stays at the
    integrator's accuracy through every switch and the morph."""
    scenario = load_scenario(bundled("square_phases"))
    res = simulate(scenario, "continuous")
    err = np.abs(res.errors_m()).max(axis=1)
    assert err[res.times_s >= 5.0].max() < 1e-6
    morph = (res.times_s >= 20.0) & (res.times_s <= 25.0)
    assert err[morph].max() < 1e-6


def test_an_agent_in_flight_takes_only_later_phases():
    scenario = load_scenario(bundled("square_phases"))
    design = design_formation(scenario)
    full = make_agent_configs(scenario, design, "f", 2)[1]
    fewer = msgspec.structs.replace(full, config_id=1, phases=full.phases[:1])
    assert phase_law.update_problem(fewer, full, 12.0, 0.04) == ""
    late = phase_law.update_problem(fewer, full, 19.99, 0.04)
    assert late.startswith("too late: phase 2 switches at t = 20.000 s")
    changed = msgspec.structs.replace(full, gain=4.0)
    assert "not gain" in phase_law.update_problem(full, changed, 3.0, 0.04)
    assert phase_law.update_problem(None, full, 3.0, 0.04) == ""  # nothing flown yet


# --- the acceptance mission on real processes (slow) ------------------------------------------


@pytest.mark.slow
@pytest.mark.lockstep
def test_phased_mission_lockstep_acceptance(tmp_path):
    """Spin 0.1 rad/s 10 s, translate 0.5 m/s 10 s, morph into a rhombus over 5 s on the move
    and hold it: 4 agent processes, plant, ground station, recorder, in lockstep sim time."""
    run = lockstep_swarm_run(bundled("square_phases"), tmp_path / "run", 32.0, prefix="phacc")
    assert run.returncode == 0, run.stderr[-3000:]
    rep = json.loads((run.out / "report.json").read_text())
    section = rep["phases"]
    phases = section["phases"]
    assert [p["phase"] for p in phases] == [0, 1, 2]
    for p in phases:
        assert p["steady_state_max_abs_error_m"] < 0.05, p
        w, v = p["angular_velocity_rad_s"], p["centroid_speed_m_s"]
        if w["design"]:
            assert w["relative_error"] < 0.02, p
        else:
            assert abs(w["measured"]) < 0.002, p
        if v["design"]:
            assert v["relative_error"] < 0.02, p
        else:
            assert v["measured"] < 0.01, p
        if p["phase"]:
            assert p["switch_max_abs_error_m"] < 0.5, p
    assert phases[0]["angular_velocity_rad_s"]["design"] == pytest.approx(0.1)
    assert phases[1]["centroid_speed_m_s"]["design"] == pytest.approx(0.5)
    assert phases[2]["morph_max_abs_error_m"] < 0.05
    # The processes fly what the sampled one-process simulation of the same law predicts (the
    # difference is MAVLink's float32 and the homes' grid, as for tests/test_lockstep.py).
    sim = simulate(load_scenario(bundled("square_phases")), "sampled")
    err = np.abs(sim.errors_m()).max(axis=1)
    in_morph = (sim.times_s >= 20.0) & (sim.times_s <= 25.0)
    assert abs(phases[2]["morph_max_abs_error_m"] - err[in_morph].max()) < 0.002
    for switch in section["switches"]:
        assert switch["agents"] == 4 and switch["same_tick"], switch
        assert set(switch["first_tick_t_s"].values()) == {switch["at_s"]}
    replay_verifies(run.mcap)


# --- swarm-ground phase on a fleet in flight (slow) -------------------------------------------


SPIN = """name = "spin-live"
duration_s = 30.0
[formation]
positions = [[0, 0], [15, 0], [15, 15], [0, 15]]
edges = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]
gain = 5.0
[motion]
angular_velocity = 0.1
[initial]
perturbation_m = 0.5
"""


def _phase_cmd(fleet: str, path, at: float, *extra: str) -> subprocess.CompletedProcess:
    argv = [PY, "-m", "ground_station", "phase", str(path), "--fleet", fleet, "--at", f"{at:g}",
            "--lockstep", "--wait-agents", "5", *extra]
    return subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=REPO)


@pytest.mark.slow
def test_live_phase_upload_refused_then_accepted(tmp_path):
    """A paced lockstep run (--speed 1): a non-rigid phase and a late one are refused with the
    reason by the ground station, a late one that passes it is refused by every agent, and none
    changes anything; a valid one is acked by every agent before its switch, all four switch on
    the same tick, and replay --verify reproduces the flight across the in-flight change."""
    scenario = tmp_path / "spin.toml"
    scenario.write_text(SPIN)
    (tmp_path / "line.toml").write_text("morph_s = 2.0\n[formation]\npositions = [[0, 0], [5, 0], [10, 0], [15, 0]]\n")
    (tmp_path / "go.toml").write_text("[motion]\nvelocity = [0.5, 0.0]\nangular_velocity = 0.0\n")
    fleet = new_fleet("phlive")
    base = free_port_base(8)
    out = tmp_path / "run"
    (tmp_path / "logs").mkdir()
    with Procs(tmp_path / "logs") as procs:
        child = procs.start("run", [
            PY, "-m", "swarm", "run", str(scenario), "--lockstep", "--speed", "1", "--out", str(out),
            "--fleet", fleet, "--agent-port-base", str(base), "--plant-port-base", str(base + 4),
        ])
        wait_for(lambda: "4 running" in procs.log("run"), 90, "the fleet running")
        bad = _phase_cmd(fleet, tmp_path / "line.toml", 20.0)
        assert bad.returncode != 0
        assert "phase refused" in bad.stderr and "not rigid" in bad.stderr, bad.stderr
        assert "flies on unchanged" in bad.stderr
        late = _phase_cmd(fleet, tmp_path / "go.toml", 1.0)
        assert late.returncode != 0 and "too late" in late.stderr, late.stderr
        now_s = float(re.search(r"mission time t = ([0-9.]+) s", late.stderr).group(1))
        seen = time.monotonic()  # paced lockstep: sim time goes at (at most) wall speed
        # Past the ground station's own check (--margin): every agent refuses it by its clock.
        past = _phase_cmd(fleet, tmp_path / "go.toml", 1.0, "--margin", "-1000")
        assert past.returncode != 0, past.stdout
        assert "not every agent took it" in past.stderr, past.stderr
        assert "too late: phase 1 switches at t = 1.000 s" in past.stderr, past.stderr
        at = float(round(now_s + time.monotonic() - seen + 6.0))
        good = _phase_cmd(fleet, tmp_path / "go.toml", at)
        assert good.returncode == 0, good.stdout + good.stderr
        ahead = float(re.search(r"acked by agents 1, 2, 3, 4 ([0-9.]+) s before its switch", good.stdout).group(1))
        assert ahead > 0.0
        wait_for(lambda: child.poll() is not None, 120, "the run to end")
        assert child.returncode == 0, procs.log("run")[-3000:]
    rep = json.loads((out / "report.json").read_text())
    switch = rep["phases"]["switches"]
    assert len(switch) == 1 and switch[0]["at_s"] == at and switch[0]["same_tick"], switch
    phases = rep["phases"]["phases"]
    assert phases[1]["centroid_speed_m_s"]["relative_error"] < 0.02
    assert phases[1]["switch_max_abs_error_m"] < 0.5
    # Each agent's configuration changed once in flight (the accepted phase), never for a refusal.
    active = {}
    for rec in iter_records(out / "run.mcap"):
        if rec.topic.endswith("/config/active"):
            cid = json.loads(rec.data)["config_id"]
            active.setdefault(rec.topic, []).append(cid)
    assert len(active) == 4
    for cids in active.values():
        assert len(dict.fromkeys(cids)) == 2, active
    replay_verifies(out / "run.mcap")


def test_mission_service_serves_and_adopts_a_phase_upload():
    """Real Zenoh: the running ground station's mission is queryable, and a design that extends
    it (a phase upload's) replaces it and is handed on; its configurations are re-derived
    exactly (the rejoiner's)."""
    from ground_station.mission import configs_of_record
    from swarm.formation.phases import phase_toml
    from swarm.formation.plan import make_design_record
    from swarm.net import transport
    from swarm.net.mission import MissionService, query_mission

    fleet = new_fleet("phms")
    base = parse_scenario(BASE)
    record = make_design_record(base, design_formation(base), fleet)
    text = BASE + phase_toml({"at_s": 12.0, "motion": {"velocity": [0.5, 0.0]}})
    phased = parse_scenario(text)
    newer = msgspec.structs.replace(make_design_record(phased, design_formation(phased), fleet), config_id=7)
    adopted = []
    with transport.open_session() as ground, transport.open_session() as other:
        with MissionService(ground, fleet, record, on_newer=adopted.append):
            got = wait_for(lambda: query_mission(other, fleet, 1.0), 10, "the mission served")
            assert got.scenario_toml == BASE
            with transport.ReliablePublisher(other, keys.ground_design(fleet)) as pub:
                wait_for(lambda: (pub.put(newer), adopted)[1], 10, "the phase upload adopted")
            assert query_mission(other, fleet, 1.0).scenario_toml == text
    assert adopted[0].config_id == 7
    assert configs_of_record(adopted[0]) == make_agent_configs(phased, design_formation(phased), fleet, 7)


def test_progress_line_names_the_phase():
    from swarm.commands.progress import progress_line

    line = progress_line(21.0, 32.0, {1: "running", 2: "running"}, 0.0012, 50.0, 2)
    assert line == "t 21.0/32 s | phase 2 | 2 running | max |e| 0.001 m | loop 50.0 Hz"
    assert "phase" not in progress_line(3.0, 32.0, {1: "running"}, 0.0012, 50.0)


def test_each_agents_own_morph_share_is_the_formations_per_agent_design():
    """What an agent solves alone during a morph (phase_law) is exactly its share of the
    minimum-norm feed-forward of the whole morphing formation (the simulator's)."""
    from swarm.formation.design import rigid_motion_velocities, solve_per_agent
    from swarm.formation.phases import mission_phases

    scenario = load_scenario(bundled("rectangle_to_hexagon"))
    morph = mission_phases(scenario)[1]
    configs = make_agent_configs(scenario, design_formation(scenario), "f", 1)
    for t in (8.0, 9.3, 11.0, 13.99):
        tau = (t - morph.at_s) / morph.morph_s
        h, dh = tau * tau * (3 - 2 * tau), 6 * tau * (1 - tau) / morph.morph_s
        shape = (1 - h) * morph.from_positions_m + h * morph.positions_m
        u = rigid_motion_velocities(shape, morph.velocity_m_s, morph.angular_velocity_rad_s)
        x = solve_per_agent(shape, morph.edges, u + dh * (morph.positions_m - morph.from_positions_m))
        for aid, cfg in configs.items():
            phase = phase_law.phase_of(cfg, round(t * 1e9))
            assert phase is not None and phase.phase == 1
            d, mu = phase_law.law_terms(cfg, phase, t)
            for row, e in enumerate(phase.edges):
                k = e.edge - 1
                want = x.mu[k] if e.tail == aid else x.mu_tilde[k]
                assert mu[row] == pytest.approx(want, abs=1e-9)
                assert d[row] == pytest.approx(np.linalg.norm(shape[e.tail - 1] - shape[e.head - 1]), abs=1e-9)
