"""Rigidity checks of the desired shape (docs/paper-notes.md item 8)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from swarm.errors import RigidityError
from swarm.formation.graph import (
    edges_from_ids,
    henneberg_framework,
    relative_vectors,
    unit_vectors,
)
from swarm.formation.rigidity import (
    bearing_rigidity_matrix,
    check_rigidity,
    degenerate_agents,
    direction_singular_values,
    require_rigid,
    required_rank,
    rigidity_matrix,
    vertex_addition_order,
)

SQUARE_M = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
PAPER_EDGES = edges_from_ids([[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]])
TETRA_M = np.array([[0, 0, 0], [15, 0, 0], [7.5, 12.990381, 0], [7.5, 4.330127, 12.247449]])
TETRA_EDGES = edges_from_ids([[1, 2], [1, 3], [1, 4], [2, 3], [2, 4], [3, 4]])


def test_paper_square_is_minimally_and_bearing_rigid():
    r = check_rigidity(SQUARE_M, PAPER_EDGES)
    assert (r.rank, r.required_rank) == (5, 5) == (r.rank, 2 * 4 - 3)
    assert r.infinitesimally_rigid and r.minimally_rigid
    assert r.bearing_kernel_dim == 3 and r.bearing_rigid
    assert r.ok and r.degenerate_agents == []
    assert r.to_dict()["problems"] == []


def test_square_without_diagonal_is_refused():
    r = check_rigidity(SQUARE_M, PAPER_EDGES[[0, 1, 3, 4]])
    assert not r.infinitesimally_rigid and not r.bearing_rigid and r.rank == 4
    with pytest.raises(RigidityError, match="not infinitesimally rigid.*rank 4"):
        require_rigid(r)


def test_redundant_edges_are_rigid_but_not_minimal():
    both_diagonals = np.vstack([PAPER_EDGES, [[1, 3]]])  # 2-4
    r = check_rigidity(SQUARE_M, both_diagonals)
    assert r.ok and r.infinitesimally_rigid and not r.minimally_rigid


def test_tetrahedron_and_its_flexible_subgraph():
    r = check_rigidity(TETRA_M, TETRA_EDGES)
    assert r.ok and r.minimally_rigid and r.rank == 3 * 4 - 6 and r.bearing_kernel_dim == 4
    r = check_rigidity(TETRA_M, TETRA_EDGES[:5])
    assert not r.infinitesimally_rigid
    # edge 3-4 gone: agents 3 and 4 keep 2 directions, which cannot span R^3
    assert r.degenerate_agents == [3, 4] and "agent 3: only 2 incident edge(s)" in r.problems[0]


def test_collinear_and_coplanar_agents_are_named():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0], [5.0, 8.0]])
    edges = edges_from_ids([[1, 2], [1, 3], [2, 3], [4, 1], [4, 2]])
    assert degenerate_agents(line, edges) == [2]
    r = check_rigidity(line, edges)
    assert (
        r.degenerate_agents == [3]
        and "agent 3: its 2 incident directions are collinear" in r.problems[0]
    )
    flat = np.array([[0, 0, 0], [15, 0, 0], [0, 15, 0], [5, 5, 0], [5, 5, 10.0]])
    edges3 = edges_from_ids(
        [[1, 2], [1, 3], [2, 3], [4, 1], [4, 2], [4, 3], [5, 1], [5, 2], [5, 3]]
    )
    r = check_rigidity(flat, edges3)
    assert 4 in r.degenerate_agents and "coplanar" in r.problems[0]
    assert direction_singular_values(SQUARE_M, PAPER_EDGES).min() == pytest.approx(1.0)


def _jacobian(f, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    x = p.ravel()
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = h
        cols.append((f((x + dx).reshape(p.shape)) - f((x - dx).reshape(p.shape))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("positions, edges", [(SQUARE_M, PAPER_EDGES), (TETRA_M, TETRA_EDGES)])
def test_matrices_are_the_jacobians(positions, edges):
    half_sq = lambda p: 0.5 * np.sum(relative_vectors(p, edges) ** 2, axis=1)  # noqa: E731
    assert np.allclose(rigidity_matrix(positions, edges), _jacobian(half_sq, positions), atol=1e-6)
    bearings = lambda p: unit_vectors(p, edges).ravel()  # noqa: E731
    rb = bearing_rigidity_matrix(positions, edges)
    assert np.allclose(rb, _jacobian(bearings, positions), atol=1e-6)
    # translations and the scaling are in the bearing kernel
    assert np.allclose(rb @ positions.ravel(), 0.0)
    assert np.allclose(rb @ np.tile(np.eye(positions.shape[1])[0], len(positions)), 0.0)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(4, 14), dims=st.sampled_from([2, 3]), seed=st.integers(0, 10_000))
@example(n=14, dims=3, seed=9864)  # certificate declines, SVD rigid
def test_vertex_addition_certificate_agrees_with_svd(n, dims, seed):
    f = henneberg_framework(n, dims, seed)
    # The certificate is sufficient, not necessary: it declines an agent whose anchor directions
    # are nearly degenerate (hypothesis found n=14, 3D, seed 9864), and the SVD decides. When it
    # certifies, it is right.
    order = vertex_addition_order(f.positions_m, f.edges)
    assert order is None or sorted(order) == list(range(n))
    r = check_rigidity(f.positions_m, f.edges)
    assert r.method == "svd" and r.ok and r.rank == required_rank(n, dims)
    # drop one edge: never certified, and the SVD agrees it is flexible
    cut = f.edges[1:]
    assert vertex_addition_order(f.positions_m, cut) is None
    assert not check_rigidity(f.positions_m, cut).infinitesimally_rigid


def test_large_frameworks_use_the_certificate_and_large_flexible_ones_the_svd():
    f = henneberg_framework(310, 2, seed=1)
    assert check_rigidity(f.positions_m, f.edges).method == "vertex-addition"
    r = check_rigidity(f.positions_m, f.edges[:-1])
    assert r.method == "svd" and not r.infinitesimally_rigid and r.rank == required_rank(310, 2) - 1
