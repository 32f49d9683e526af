"""Frameworks: incidence matrix, relative vectors, distances, the Henneberg generator."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.formation.graph import (
    centroid_offsets,
    degrees,
    distances,
    edges_from_ids,
    edges_to_ids,
    henneberg_framework,
    incidence_matrix,
    neighbours,
    relative_vectors,
    unit_vectors,
)
from swarm.formation.rigidity import check_rigidity, minimal_edge_count

SQUARE_M = np.array([[0.0, 0.0], [15.0, 0.0], [15.0, 15.0], [0.0, 15.0]])
PAPER_EDGES = edges_from_ids([[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]])


def test_incidence_matrix_is_the_papers_b():
    printed_b = np.array(
        [[1, 0, -1, 0, -1], [-1, 1, 0, 0, 0], [0, -1, 1, -1, 0], [0, 0, 0, 1, 1]], dtype=float
    )
    assert np.array_equal(incidence_matrix(4, PAPER_EDGES), printed_b)


def test_relative_vectors_are_b_bar_transpose_p():
    b_bar = np.kron(incidence_matrix(4, PAPER_EDGES), np.eye(2))
    z = relative_vectors(SQUARE_M, PAPER_EDGES)
    assert np.allclose(z.ravel(), b_bar.T @ SQUARE_M.ravel())
    assert np.allclose(z[0], [-15.0, 0.0])  # z_1 = p_1 - p_2
    assert np.allclose(distances(SQUARE_M, PAPER_EDGES), [15, 15, 15 * np.sqrt(2), 15, 15])
    assert np.allclose(np.linalg.norm(unit_vectors(SQUARE_M, PAPER_EDGES), axis=1), 1.0)


def test_ids_are_one_based_outside_and_zero_based_inside():
    ids = [[1, 2], [2, 3], [3, 1], [4, 3], [4, 1]]
    assert edges_from_ids(ids)[0].tolist() == [0, 1]
    assert edges_to_ids(edges_from_ids(ids)) == ids
    assert degrees(4, PAPER_EDGES).tolist() == [3, 2, 3, 2]
    assert neighbours(4, PAPER_EDGES)[0] == [1, 2, 3]
    assert np.allclose(centroid_offsets(SQUARE_M)[0], [-7.5, -7.5])


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("n", [4, 5, 9, 30, 120])
def test_henneberg_frameworks_are_minimally_rigid(n, dims):
    if n < dims + 1:
        pytest.skip("too few agents")
    f = henneberg_framework(n, dims, seed=n)
    assert f.positions_m.shape == (n, dims)
    assert f.n_edges == minimal_edge_count(n, dims)
    pairs = {tuple(sorted(e)) for e in f.edges.tolist()}
    assert len(pairs) == f.n_edges and all(a != b for a, b in pairs)  # no duplicate, no self edge
    report = check_rigidity(f.positions_m, f.edges)
    assert report.ok and report.minimally_rigid and report.method == "svd"
    gaps = np.linalg.norm(f.positions_m[:, None] - f.positions_m[None], axis=2) + np.eye(n) * 1e9
    assert gaps.min() >= 0.4 * 10.0 - 1e-9  # general position with a minimum separation


def test_henneberg_is_deterministic_and_scales():
    a, b = henneberg_framework(50, 2, seed=3), henneberg_framework(50, 2, seed=3)
    assert np.array_equal(a.positions_m, b.positions_m) and np.array_equal(a.edges, b.edges)
    assert not np.array_equal(a.positions_m, henneberg_framework(50, 2, seed=4).positions_m)
    big = henneberg_framework(10_000, 2, seed=0)
    assert big.n_edges == 2 * 10_000 - 3
    report = check_rigidity(big.positions_m, big.edges)
    assert report.ok and report.method == "vertex-addition"


def test_henneberg_refuses_too_few_agents():
    with pytest.raises(ValueError):
        henneberg_framework(3, 3)
