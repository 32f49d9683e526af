"""Frameworks: agents 1..n at positions p (n, m), edges (tail, head), the incidence matrix B.

Internally every array is 0-based: agent i is row i - 1 of `positions`, edge k is row k - 1 of
`edges`. Ids are 1-based only on the wire, in JSON and in scenario files; `edges_from_ids`
and `edges_to_ids` are the two crossings.

Also the Henneberg generator of minimally rigid frameworks for any n (large test scenarios).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

__all__ = [
    "Framework",
    "edges_from_ids",
    "edges_to_ids",
    "incidence_matrix",
    "relative_vectors",
    "distances",
    "unit_vectors",
    "neighbours",
    "degrees",
    "centroid_offsets",
    "henneberg_framework",
]


@dataclass(frozen=True)
class Framework:
    """A graph with positions: positions_m (n, m) with m = 2 or 3, edges (E, 2) 0-based (tail, head)."""

    positions_m: np.ndarray
    edges: np.ndarray

    @property
    def n_agents(self) -> int:
        return int(self.positions_m.shape[0])

    @property
    def dims(self) -> int:
        return int(self.positions_m.shape[1])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])


def edges_from_ids(edge_ids: list[list[int]] | np.ndarray) -> np.ndarray:
    """1-based (tail, head) pairs -> (E, 2) 0-based int array."""
    return np.asarray(edge_ids, dtype=np.int64).reshape(-1, 2) - 1


def edges_to_ids(edges: np.ndarray) -> list[list[int]]:
    """(E, 2) 0-based -> 1-based [[tail, head], ...]."""
    return (np.asarray(edges, dtype=np.int64) + 1).tolist()


def incidence_matrix(n_agents: int, edges: np.ndarray) -> np.ndarray:
    """The paper's B (n, E): +1 at the tail, -1 at the head of each edge."""
    e_count = edges.shape[0]
    b = np.zeros((n_agents, e_count))
    cols = np.arange(e_count)
    b[edges[:, 0], cols] = 1.0
    b[edges[:, 1], cols] = -1.0
    return b


def relative_vectors(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """z_k = p_tail - p_head, (E, m) (the paper's z = B^T p)."""
    return positions_m[edges[:, 0]] - positions_m[edges[:, 1]]


def distances(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """||z_k|| for every edge, (E,), m."""
    return np.linalg.norm(relative_vectors(positions_m, edges), axis=1)


def unit_vectors(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """zhat_k, (E, m). Coincident endpoints give NaN rows: callers validate distances first."""
    z = relative_vectors(positions_m, edges)
    with np.errstate(invalid="ignore", divide="ignore"):
        return z / np.linalg.norm(z, axis=1)[:, None]


def neighbours(n_agents: int, edges: np.ndarray) -> list[list[int]]:
    """0-based neighbour lists, each sorted."""
    out: list[set[int]] = [set() for _ in range(n_agents)]
    for tail, head in edges.tolist():
        out[tail].add(head)
        out[head].add(tail)
    return [sorted(s) for s in out]


def degrees(n_agents: int, edges: np.ndarray) -> np.ndarray:
    """Number of incident edges per agent, (n,)."""
    return np.bincount(edges.ravel(), minlength=n_agents)


def centroid_offsets(positions_m: np.ndarray) -> np.ndarray:
    """r_i = p_i - centroid, (n, m): the lever arms of the formation body frame O_b."""
    return positions_m - positions_m.mean(axis=0)


def henneberg_framework(
    n_agents: int,
    dims: int = 2,
    seed: int = 0,
    spacing_m: float = 10.0,
    min_direction_sv: float = 0.3,
) -> Framework:
    """A minimally rigid framework by Henneberg type-I vertex additions, for any n >= dims + 1.

    Points: a jittered grid (cell `spacing_m`, jitter +-0.3 cell), so they are in general
    position and at least 0.4 * spacing_m apart. The first dims + 1 points (a seed point and
    its nearest ones) form a triangle / tetrahedron; every further point, taken in order of
    distance from the seed, joins `dims` already placed nearby points. A vertex joined to
    `dims` points along linearly independent directions keeps the framework infinitesimally
    rigid, so we only accept neighbour sets whose unit directions have smallest singular value
    >= min_direction_sv. Edges point from the new vertex (tail) to the older one (head).
    """
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    if n_agents < dims + 1:
        raise ValueError(f"need at least {dims + 1} agents in {dims}D, got {n_agents}")
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    side = int(np.ceil(n_agents ** (1.0 / dims)))
    while side**dims < n_agents:
        side += 1
    grid = np.stack(np.meshgrid(*[np.arange(side)] * dims, indexing="ij"), axis=-1).reshape(
        -1, dims
    )
    cells = grid[rng.permutation(len(grid))[:n_agents]].astype(float)
    points = (cells + rng.uniform(-0.3, 0.3, cells.shape)) * spacing_m

    centre = points.mean(axis=0)
    first = int(np.argmin(np.linalg.norm(points - centre, axis=1)))
    order = np.argsort(np.linalg.norm(points - points[first], axis=1), kind="stable")
    points = points[order]
    tree = cKDTree(points)

    edges: list[tuple[int, int]] = [pair for pair in combinations(range(dims + 1), 2)]
    for new in range(dims + 1, n_agents):
        k = min(n_agents, 4 * dims + 4)
        while True:
            _, idx = tree.query(points[new], k=k)
            older = [int(j) for j in np.atleast_1d(idx) if j < new]
            chosen = _independent_subset(points, new, older, dims, min_direction_sv)
            if chosen is not None or k >= n_agents:
                break
            k = min(n_agents, 2 * k)
        if chosen is None:
            # Every nearby triple was badly spread: accept any independent one among the
            # nearest placed points rather than fail.
            by_distance = np.argsort(np.linalg.norm(points[:new] - points[new], axis=1))
            chosen = _independent_subset(points, new, by_distance.tolist(), dims, 1e-6)
        if chosen is None:
            raise RuntimeError(f"no independent neighbours for generated vertex {new + 1}")
        edges.extend((new, j) for j in chosen)
    return Framework(points, np.asarray(edges, dtype=np.int64))


def _independent_subset(
    points: np.ndarray, new: int, candidates: list[int], dims: int, min_sv: float
) -> list[int] | None:
    """The first `dims` of the nearest candidates whose unit directions from `new` are spread."""
    for subset in combinations(candidates[: 3 * dims + 2], dims):
        dirs = points[new] - points[list(subset)]
        dirs = dirs / np.linalg.norm(dirs, axis=1)[:, None]
        if np.linalg.svd(dirs, compute_uv=False)[-1] >= min_sv:
            return list(subset)
    return None
