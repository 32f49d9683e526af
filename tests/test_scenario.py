"""Scenario files: typed decode, validation naming the key, bundled files, initial conditions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarm.commands.design import main as design_main
from swarm.errors import ScenarioError, SwarmError
from swarm.formation.design import design_formation
from swarm.formation.graph import henneberg_framework
from swarm.formation.scenario import (
    SCENARIO_DIR,
    bundled,
    ground_positions_ned_m,
    henneberg_scenario_toml,
    initial_conditions,
    load_scenario,
    parse_scenario,
    scenario_toml,
    takeoff_altitudes_m,
    to_world_ned_m,
)
from swarm.messages import ScalingRamp, ScalingSine

BAD = sorted((Path(__file__).parent / "data" / "bad_scenarios").glob("*.toml"))


def _expected(path: Path) -> list[str]:
    return [
        line.removeprefix("# expect:").strip()
        for line in path.read_text().splitlines()
        if line.startswith("# expect:")
    ]


def test_the_bad_corpus_is_broad():
    assert len(BAD) >= 40
    assert all(_expected(p) for p in BAD)


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_bad_scenarios_are_refused_naming_the_problem(path, capsys):
    with pytest.raises(SwarmError) as info:
        design_formation(load_scenario(path))
    message = str(info.value)
    for part in _expected(path):
        assert part in message, f"{path.name}: {part!r} not in {message!r}"
    assert str(path) in message  # which file
    assert design_main([str(path)]) == 2
    assert _expected(path)[0] in capsys.readouterr().err


def test_paper_square_is_the_papers_section_v():
    scn = load_scenario(bundled("paper_square.toml"))
    assert scn.name == "paper-square" and scn.duration_s == 20.0 and scn.dims == 2
    assert scn.positions_m.tolist() == [[0, 0], [15, 0], [15, 15], [0, 15]]
    assert scn.edge_ids == [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]
    assert scn.gain == 5.0 and scn.scaling == ScalingSine(amplitude=0.26667, omega=1.5)
    assert not scn.compensate_rotation
    mu, mu_tilde = scn.explicit_parameters["rotation"]
    assert mu.tolist() == mu_tilde.tolist() == [-1, -1, 0, 1, -1]
    mu, mu_tilde = scn.explicit_parameters["scaling"]
    assert mu.tolist() == [7.5, 7.5, 0, 7.5, 7.5] and mu_tilde.tolist() == [
        -7.5,
        -7.5,
        0,
        -7.5,
        -7.5,
    ]
    assert scn.rate_hz == 50.0 and scn.altitude_m == 10.0 and scn.neighbour_timeout_s == 0.5
    offset = scn.initial_positions_m - scn.positions_m
    assert np.all(np.abs(offset) <= 3.0) and np.abs(offset).max() > 1.0  # 3 m box, seed 0
    rng = np.random.default_rng(0)  # documented: perturbation first, then the headings
    assert np.allclose(offset, rng.uniform(-3, 3, (4, 2)))
    assert np.allclose(scn.headings_rad, rng.uniform(-math.pi, math.pi, 4))
    assert scn.rigidity.minimally_rigid


def test_bundled_files_all_load_and_bundled_names_them():
    names = sorted(p.name for p in SCENARIO_DIR.glob("*.toml"))
    assert {"paper_square.toml", "tetrahedron_3d.toml", "henneberg_20.toml"} <= set(names)
    for name in names:
        scn = load_scenario(bundled(name))
        design_formation(scn)
    assert (
        bundled("paper_square")
        == bundled("paper_square.toml")
        == SCENARIO_DIR / "paper_square.toml"
    )
    with pytest.raises(ScenarioError, match="no bundled scenario 'nope'.*paper_square"):
        bundled("nope")


HENNEBERG_20 = dict(
    name="henneberg-20",
    description="20 agents, minimally rigid (Henneberg type-I, seed 39): translate, spin, grow 25 percent",
    duration_s=60.0,
    gain=5.0,
    velocity_m_s=[0.5, 0.0],
    angular_velocity_rad_s=0.05,
    scaling={"kind": "ramp", "from": 1.0, "to": 1.25, "start_s": 10.0, "duration_s": 20.0},
    perturbation_m=1.0,
    initial_seed=1,
)


def test_the_20_agent_file_is_what_the_generator_makes():
    call = (
        "henneberg_scenario_toml(20, 2, 39, "
        + ", ".join(f"{k}={v!r}" for k, v in HENNEBERG_20.items())
        + ")"
    )
    header = (
        "A generated 20-agent 2D formation (tests/test_scenario.py regenerates and compares it):\n  swarm.formation.scenario."
        + call
    )
    text = henneberg_scenario_toml(20, 2, 39, header=header, **HENNEBERG_20)
    assert bundled("henneberg_20.toml").read_text() == text
    scn = load_scenario(bundled("henneberg_20.toml"))
    assert scn.n_agents == 20 and scn.n_edges == 37 and scn.rigidity.minimally_rigid
    assert scn.scaling == ScalingRamp(scale_to=1.25, start_s=10.0, duration_s=20.0)


@pytest.mark.parametrize("dims", [2, 3])
def test_generated_toml_round_trips_exactly(dims):
    f = henneberg_framework(12, dims, seed=5)
    scn = parse_scenario(
        scenario_toml(
            "gen",
            f,
            velocity_m_s=[1.0] * dims,
            angular_velocity_rad_s=0.1 if dims == 2 else [0, 0, 0.1],
        )
    )
    assert np.array_equal(scn.positions_m, f.positions_m) and np.array_equal(scn.edges, f.edges)


def test_initial_conditions_2d():
    scn = load_scenario(bundled("paper_square.toml"))
    ned, yaw = initial_conditions(scn)
    assert ned.shape == (4, 3) and yaw.shape == (4,)
    assert np.allclose(ned[:, :2], scn.initial_positions_m)  # x = north, y = east
    assert np.all(ned[:, 2] == -10.0)  # at altitude_m
    ground = ground_positions_ned_m(scn)
    assert np.allclose(ground[:, :2], ned[:, :2]) and np.all(ground[:, 2] == 0.0)  # start landed
    assert takeoff_altitudes_m(scn).tolist() == [10.0] * 4


def test_initial_conditions_3d_are_not_coplanar():
    scn = load_scenario(bundled("tetrahedron_3d.toml"))
    ned, _ = initial_conditions(scn)
    z0 = scn.initial_positions_m[:, 2]
    assert np.allclose(ned[:, 2], -(10.0 + z0))  # z = up above altitude_m
    assert np.allclose(takeoff_altitudes_m(scn), 10.0 + z0)
    assert np.all(ground_positions_ned_m(scn)[:, 2] == 0.0)
    centred = ned - ned.mean(axis=0)
    assert np.linalg.svd(centred, compute_uv=False)[-1] > 1.0  # a real tetrahedron, not flat
    assert np.allclose(to_world_ned_m(np.array([[1.0, 2.0, 3.0]]), 10.0), [[1.0, 2.0, -13.0]])


def test_explicit_initial_positions_and_headings():
    text = (
        bundled("paper_square.toml")
        .read_text()
        .replace(
            'perturbation_m = 3.0\nseed = 0\nheadings_deg = "random"',
            "positions = [[1, 1], [14, 0], [15, 16], [0, 15]]\nheadings_deg = [0, 90, 180, -90]",
        )
    )
    scn = parse_scenario(text)
    assert scn.initial_positions_m.tolist() == [[1, 1], [14, 0], [15, 16], [0, 15]]
    assert np.allclose(scn.headings_rad, np.radians([0, 90, 180, -90]))


def test_defaults_for_optional_sections():
    scn = parse_scenario(
        'name = "min"\nduration_s = 5.0\n[formation]\npositions = [[0, 0], [15, 0], [15, 15], [0, 15]]\n'
        "edges = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]\ngain = 5.0\n"
    )
    assert (
        scn.velocity_m_s is None
        and scn.angular_velocity_rad_s is None
        and scn.explicit_parameters == {}
    )
    assert np.array_equal(scn.initial_positions_m, scn.positions_m)  # no perturbation by default
    assert scn.rate_hz == 50.0 and scn.altitude_m == 10.0 and scn.neighbour_timeout_s == 0.5
    d = design_formation(scn)
    assert np.allclose(d.rotation.stacked, 0.0) and np.allclose(d.translation.stacked, 0.0)


def test_missing_file():
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario("/nonexistent/x.toml")
