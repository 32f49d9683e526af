"""The control law (swarm/law.py): per-agent and vectorized forms agree; covariance; e = 0."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.errors import DesignError
from swarm.formation.graph import distances, henneberg_framework
from swarm.formation.law import HEAD, TAIL, agent_velocity, formation_velocities, mu_at


def per_agent(p, edges, d, mu, mu_tilde, gain):
    """Every agent on its own, from only its incident edges, as an agent process does."""
    out = np.zeros_like(p)
    for i in range(len(p)):
        ks = [k for k, (a, b) in enumerate(edges.tolist()) if i in (a, b)]
        z = p[edges[ks, 0]] - p[edges[ks, 1]]
        role = np.array([TAIL if edges[k, 0] == i else HEAD for k in ks])
        own_mu = np.array([mu[k] if edges[k, 0] == i else mu_tilde[k] for k in ks])
        out[i] = agent_velocity(z, role, d[ks], own_mu, gain)
    return out


@settings(max_examples=30, deadline=None)
@given(n=st.integers(4, 15), dims=st.sampled_from([2, 3]), seed=st.integers(0, 2**31 - 1))
def test_per_agent_equals_vectorized(n, dims, seed):
    rng = np.random.default_rng(seed)
    f = henneberg_framework(n, dims, seed % 1000)
    p = f.positions_m + rng.normal(scale=2.0, size=f.positions_m.shape)
    e_count = f.n_edges
    d = distances(f.positions_m, f.edges) * rng.uniform(0.5, 1.5, e_count)
    mu, mu_tilde = rng.normal(size=e_count), rng.normal(size=e_count)
    gain = float(rng.uniform(0.1, 10.0))
    vec = formation_velocities(p, f.edges, d, mu, mu_tilde, gain)
    assert np.allclose(per_agent(p, f.edges, d, mu, mu_tilde, gain), vec, rtol=0, atol=1e-12)


def test_frame_covariance():
    rng = np.random.default_rng(1)
    z = rng.normal(size=(3, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))  # an orthogonal change of frame
    args = (
        np.array([TAIL, HEAD, TAIL]),
        np.array([1.0, 2.0, 3.0]),
        np.array([0.3, -0.2, 0.1]),
        5.0,
    )
    assert np.allclose(agent_velocity(z @ q.T, *args), q @ agent_velocity(z, *args), atol=1e-12)


def test_at_the_desired_shape_without_parameters_nobody_moves():
    f = henneberg_framework(10, 2, 0)
    d = distances(f.positions_m, f.edges)
    zeros = np.zeros(f.n_edges)
    assert np.allclose(
        formation_velocities(f.positions_m, f.edges, d, zeros, zeros, 5.0), 0.0, atol=1e-12
    )


def test_gradient_sign_pulls_a_stretched_edge_together():
    p = np.array([[0.0, 0.0], [12.0, 0.0]])
    edges = np.array([[0, 1]])
    u = formation_velocities(p, edges, np.array([10.0]), np.zeros(1), np.zeros(1), 1.0)
    assert np.allclose(u, [[2.0, 0.0], [-2.0, 0.0]])  # e = +2: tail and head approach


def test_coincident_agents_raise():
    with pytest.raises(DesignError, match="coincide"):
        agent_velocity(np.zeros((1, 2)), np.array([TAIL]), np.array([1.0]), np.zeros(1), 1.0)
    with pytest.raises(DesignError, match="coincide"):
        formation_velocities(
            np.zeros((2, 2)), np.array([[0, 1]]), np.ones(1), np.zeros(1), np.zeros(1), 1.0
        )


def test_mu_at_composes_the_components():
    assert np.allclose(
        mu_at(np.array([1.0]), np.array([2.0]), np.array([3.0]), 0.5, 2.0), [1 + 4 + 1.5]
    )
