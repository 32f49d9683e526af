"""Motion-parameter design: the paper's kernel method, the per-agent method, explicit vectors,
and the plan the ground station sends (docs/paper-notes.md items 1-6)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.commands.design import main as design_main
from swarm.errors import DesignError
from swarm.formation.design import (
    EdgeParameters,
    design_formation,
    design_parameters,
    fit_rigid_motion,
    motion_spaces,
    produced_motion,
    produced_velocities,
    rigid_motion_velocities,
    solve_per_agent,
    transfer_matrix,
)
from swarm.formation.graph import edges_from_ids, henneberg_framework
from swarm.formation.plan import make_agent_configs, make_design_record
from swarm.formation.scenario import bundled, load_scenario, parse_scenario
from swarm.messages import AgentConfig, DesignRecord, decode, encode

SQUARE_M = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
PAPER_EDGES = edges_from_ids([[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]])
PRINTED_MU_OMEGA = np.array([-1.0, -1.0, 0.0, 1.0, -1.0])  # w = 1, mu = mu_tilde
SIGMA = 7.5 * np.array([1.0, 1.0, 0.0, 1.0, 1.0])  # mu_s = s' SIGMA, mu_tilde_s = -s' SIGMA
TETRA_M = np.array([[0, 0, 0], [15, 0, 0], [7.5, 12.990381, 0], [7.5, 4.330127, 12.247449]])
TETRA_EDGES = edges_from_ids([[1, 2], [1, 3], [1, 4], [2, 3], [2, 4], [3, 4]])


def t_times(params: EdgeParameters, positions=SQUARE_M, edges=PAPER_EDGES) -> np.ndarray:
    """T(zhat*) [mu; mu_tilde]: the velocities the parameters give (docs/paper-notes.md item 4)."""
    return transfer_matrix(positions, edges) @ params.stacked


def test_t_is_the_law_at_the_desired_shape():
    rng = np.random.default_rng(0)
    params = EdgeParameters(rng.normal(size=5), rng.normal(size=5))
    assert np.allclose(
        t_times(params),
        produced_velocities(SQUARE_M, PAPER_EDGES, params.mu, params.mu_tilde).ravel(),
    )


@pytest.mark.parametrize("method", ["per_agent", "kernel"])
def test_paper_square_rotation_and_scaling_match_the_printed_vectors(method):
    d = design_parameters(SQUARE_M, PAPER_EDGES, angular_velocity_rad_s=1 / 7.5, method=method)
    printed_rotation = EdgeParameters(PRINTED_MU_OMEGA, PRINTED_MU_OMEGA)
    assert np.allclose(t_times(d.rotation), t_times(printed_rotation), atol=1e-12)
    # the printed mu_omega is the minimum-norm solution, so even the elements agree
    assert np.allclose(d.rotation.stacked, printed_rotation.stacked, atol=1e-12)
    printed_scaling = EdgeParameters(SIGMA, -SIGMA)
    assert np.allclose(t_times(d.scaling), t_times(printed_scaling), atol=1e-12)
    # ... the printed mu_s is not minimum-norm (0 on the diagonal): different elements, same motion
    assert not np.allclose(d.scaling.stacked, printed_scaling.stacked)
    assert np.linalg.norm(d.scaling.stacked) < np.linalg.norm(printed_scaling.stacked)


def test_printed_vectors_produce_the_noted_motions():
    spin = produced_motion(
        SQUARE_M, PAPER_EDGES, EdgeParameters(PRINTED_MU_OMEGA, PRINTED_MU_OMEGA)
    )
    assert spin.angular_velocity_rad_s == pytest.approx(1 / 7.5, abs=1e-12)  # axis 1 toward axis 2
    assert np.allclose(spin.velocity_m_s, 0.0) and abs(spin.scale_rate_1_s) < 1e-12
    grow = produced_motion(SQUARE_M, PAPER_EDGES, EdgeParameters(SIGMA, -SIGMA))
    assert grow.scale_rate_1_s == pytest.approx(1.0) and abs(grow.angular_velocity_rad_s) < 1e-12
    assert grow.residual_m_s < 1e-12


def test_spaces_dimensions_2d_and_3d():
    assert motion_spaces(SQUARE_M, PAPER_EDGES).dims() == {"kernel": 2, "U": 2, "W": 1, "S": 1}
    assert motion_spaces(TETRA_M, TETRA_EDGES).dims() == {"kernel": 0, "U": 3, "W": 3, "S": 1}


def test_spaces_mean_what_they_say():
    sp = motion_spaces(SQUARE_M, PAPER_EDGES)
    t = transfer_matrix(SQUARE_M, PAPER_EDGES)
    assert np.allclose(t @ sp.kernel, 0.0)
    for col in sp.translation.T:  # every agent gets the same velocity
        motion = fit_rigid_motion(SQUARE_M, (t @ col).reshape(4, 2))
        assert motion.residual_m_s < 1e-12 and abs(motion.angular_velocity_rad_s) < 1e-12
    rot = fit_rigid_motion(SQUARE_M, (t @ sp.rotation[:, 0]).reshape(4, 2))
    assert (
        rot.residual_m_s < 1e-12
        and abs(rot.angular_velocity_rad_s) > 1e-3
        and abs(rot.scale_rate_1_s) < 1e-12
    )
    grow = fit_rigid_motion(SQUARE_M, (t @ sp.scaling[:, 0]).reshape(4, 2))
    assert grow.residual_m_s < 1e-12 and abs(grow.scale_rate_1_s) > 1e-3


def _framework(n: int, dims: int, seed: int):
    f = henneberg_framework(n, dims, seed)
    return f.positions_m, f.edges


@settings(max_examples=20, deadline=None)
@given(
    n=st.integers(4, 12),
    dims=st.sampled_from([2, 3]),
    seed=st.integers(0, 10_000),
    v=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    w=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
)
def test_both_methods_give_the_same_velocities(n, dims, seed, v, w):
    p, e = _framework(n, dims, seed)
    velocity = np.array(v[:dims])
    omega = w[2] if dims == 2 else np.array(w)
    a = design_parameters(
        p, e, velocity_m_s=velocity, angular_velocity_rad_s=omega, method="per_agent"
    )
    b = design_parameters(
        p, e, velocity_m_s=velocity, angular_velocity_rad_s=omega, method="kernel"
    )
    for name, want in (
        ("translation", rigid_motion_velocities(p, velocity_m_s=velocity)),
        ("rotation", rigid_motion_velocities(p, angular_velocity_rad_s=omega)),
        ("scaling", rigid_motion_velocities(p, scale_rate_1_s=1.0)),
    ):
        ua = t_times(a.component(name), p, e)
        assert np.allclose(ua, t_times(b.component(name), p, e), atol=1e-9)
        assert np.allclose(ua, want.ravel(), atol=1e-9)
        # both are the minimum-norm solution
        assert np.allclose(a.component(name).stacked, b.component(name).stacked, atol=1e-8)


def test_per_agent_design_scales_to_many_agents():
    p, e = _framework(5000, 2, 1)
    d = design_parameters(p, e, velocity_m_s=[1.0, 0.0], angular_velocity_rad_s=0.01)
    u = produced_velocities(p, e, d.rotation.mu, d.rotation.mu_tilde)
    assert np.allclose(u, rigid_motion_velocities(p, angular_velocity_rad_s=0.01), atol=1e-9)


def test_degenerate_agent_cannot_be_designed():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0], [5.0, 8.0]])
    edges = edges_from_ids([[1, 2], [1, 3], [2, 3], [4, 1], [4, 2]])
    with pytest.raises(DesignError, match="agent"):
        solve_per_agent(line, edges, np.ones((4, 2)))


def test_paper_scenario_design_uses_the_explicit_vectors():
    scn = load_scenario(bundled("paper_square.toml"))
    d = design_formation(scn)
    assert d.sources == {"translation": "designed", "rotation": "explicit", "scaling": "explicit"}
    assert d.angular_velocity_rad_s == pytest.approx(1 / 7.5, rel=1e-12)
    assert np.array_equal(d.rotation.mu, PRINTED_MU_OMEGA) and np.array_equal(
        d.scaling.mu_tilde, -SIGMA
    )
    assert np.allclose(d.translation.stacked, 0.0)
    mu, mu_tilde = d.mu_at(scn.scaling, 0.0)  # s'(0) = 0.26667 * 1.5
    assert np.allclose(mu, PRINTED_MU_OMEGA + 0.26667 * 1.5 * SIGMA)


def test_tetrahedron_design_3d():
    scn = load_scenario(bundled("tetrahedron_3d.toml"))
    d = design_formation(scn)
    assert set(d.sources.values()) == {"designed"}
    assert np.allclose(d.angular_velocity_rad_s, [0.0, 0.0, 0.1])
    spin = produced_motion(scn.positions_m, scn.edges, d.rotation)
    assert np.allclose(spin.angular_velocity_rad_s, [0.0, 0.0, 0.1]) and spin.residual_m_s < 1e-12


SQUARE_TOML = """
name = "sq"
duration_s = 10.0
[formation]
positions = [[0, 0], [15, 0], [15, 15], [0, 15]]
edges = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]
gain = 5.0
"""


def test_explicit_rotation_may_carry_translation_and_must_agree_with_motion():
    # the printed mu_omega plus a translation part, given as one explicit rotation vector
    trans = design_parameters(SQUARE_M, PAPER_EDGES, velocity_m_s=[1.0, 0.0]).translation
    mu = PRINTED_MU_OMEGA + trans.mu
    mu_tilde = PRINTED_MU_OMEGA + trans.mu_tilde
    text = (
        SQUARE_TOML + f"[parameters.rotation]\nmu = {mu.tolist()}\nmu_tilde = {mu_tilde.tolist()}\n"
    )
    d = design_formation(parse_scenario(text))
    assert np.allclose(d.velocity_m_s, [1.0, 0.0]) and d.angular_velocity_rad_s == pytest.approx(
        1 / 7.5
    )
    with pytest.raises(DesignError, match="motion.velocity"):
        design_formation(
            parse_scenario(
                text.replace("gain = 5.0", "gain = 5.0\n[motion]\nvelocity = [0.0, 0.0]")
            )
        )


def test_explicit_translation_must_not_rotate():
    text = (
        SQUARE_TOML
        + f"[parameters.translation]\nmu = {PRINTED_MU_OMEGA.tolist()}\nmu_tilde = {PRINTED_MU_OMEGA.tolist()}\n"
    )
    with pytest.raises(DesignError, match="parameters.translation: the vectors also rotate"):
        design_formation(parse_scenario(text))


# --- plan -----------------------------------------------------------------------------------


def test_agent_configs_hold_only_each_agents_share():
    scn = load_scenario(bundled("paper_square.toml"))
    d = design_formation(scn)
    configs = make_agent_configs(scn, d, "f1", 7)
    assert sorted(configs) == [1, 2, 3, 4]
    for agent_id, cfg in configs.items():
        assert decode(encode(cfg), AgentConfig) == cfg  # a valid wire message
        assert cfg.fleet == "f1" and cfg.config_id == 7 and cfg.agent_id == agent_id
        assert cfg.gain == 5.0 and cfg.rate_hz == 50.0 and cfg.altitude_m == 10.0 and cfg.dims == 2
        assert cfg.scaling == scn.scaling and cfg.neighbour_timeout_s == 0.5
        assert all(agent_id in (e.tail, e.head) for e in cfg.edges)
        for e in cfg.edges:
            k = e.edge - 1  # 1-based on the wire
            side = d.rotation.mu if e.tail == agent_id else d.rotation.mu_tilde
            assert e.mu.rotation == side[k]
            assert e.d_star_m == pytest.approx(scn.desired_distances_m[k])
    assert [e.edge for e in configs[1].edges] == [1, 3, 5]  # agent 1: tail of 1, head of 3 and 5
    assert [e.mu.scaling for e in configs[1].edges] == [7.5, 0.0, -7.5]
    # the shares together are the whole design: every edge twice (tail and head)
    assert sum(len(c.edges) for c in configs.values()) == 2 * scn.n_edges


def test_design_record_and_3d_altitudes():
    scn = load_scenario(bundled("tetrahedron_3d.toml"))
    d = design_formation(scn)
    rec = make_design_record(scn, d, "f2", stamp_ns=123)
    assert decode(encode(rec), DesignRecord) == rec
    assert rec.dims == 3 and rec.angular_velocity == [0.0, 0.0, 0.1] and rec.stamp_ns == 123
    assert [e.id for e in rec.edges] == [1, 2, 3, 4, 5, 6] and rec.edges[0].tail == 1
    assert rec.rigidity["minimally_rigid"] and rec.scenario_toml == scn.source_toml
    altitudes = [c.altitude_m for c in make_agent_configs(scn, d, "f2", 1).values()]
    assert altitudes == pytest.approx((10.0 + scn.initial_positions_m[:, 2]).tolist())
    assert len(set(np.round(altitudes, 6))) == 4  # the 3D start is not coplanar


# --- swarm design -----------------------------------------------------------------------------


def test_design_cli_json(capsys):
    assert design_main([str(bundled("paper_square.toml")), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) >= {"agents", "edges", "rigidity"}
    edge = doc["edges"][2]
    assert (edge["id"], edge["tail"], edge["head"]) == (3, 3, 1)
    assert edge["distance"] == pytest.approx(15 * np.sqrt(2))
    assert set(edge["mu"]) == {"translation", "rotation", "scaling"} == set(edge["mu_tilde"])
    assert [e["mu"]["rotation"] for e in doc["edges"]] == PRINTED_MU_OMEGA.tolist()
    assert doc["rigidity"]["minimally_rigid"] and doc["agents"][0]["id"] == 1
    assert doc["agents"][0]["velocity"]["scaling"] == pytest.approx(
        [-7.5, -7.5]
    )  # r_1, per unit ds/dt


def test_design_cli_text_and_kernel_method(capsys):
    assert design_main([str(bundled("tetrahedron_3d.toml")), "--method", "kernel"]) == 0
    out = capsys.readouterr().out
    assert "rank 6 of 6" in out and "kernel" in out


def test_design_cli_refuses_with_a_reason(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SQUARE_TOML.replace("[3, 1], ", ""))
    assert design_main([str(bad)]) == 2
    assert "not infinitesimally rigid" in capsys.readouterr().err


def test_design_cli_as_a_module():
    out = subprocess.run(
        [sys.executable, "-m", "swarm.commands.design", str(bundled("henneberg_20.toml")), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    assert len(json.loads(out.stdout)["agents"]) == 20
