"""Rigidity of the desired shape: distance, bearing, and per-agent degeneracy
(docs/paper-notes.md item 8).

- Infinitesimal (distance) rigidity: rank R(z) = mn - m(m+1)/2, R(z) = D_z^T B^T (paper, sec. II).
- Minimal rigidity: additionally |E| = 2n - 3 (2D) / 3n - 6 (3D).
- Infinitesimal bearing rigidity: the kernel of the bearing rigidity matrix R_B holds only
  translations and the scaling, dimension m + 1.
- Degeneracy: every agent needs m linearly independent incident directions (not all collinear
  in 2D / coplanar in 3D), else it cannot produce an arbitrary velocity from its unit vectors.

Small frameworks are checked by SVD. Large ones (dense SVD is O((mn)^3)) are certified by
vertex additions: starting from an edge (2D) or a triangle (3D), add any agent joined to
already certified agents along m independent directions. Such an addition keeps both distance
and bearing infinitesimal rigidity (the new agent's velocity is pinned once the others are), so
a complete ordering proves both. If no ordering exists (e.g. graphs that need Henneberg type-II
steps) we fall back to the SVD, up to a size limit.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm.errors import RigidityError
from swarm.formation.graph import degrees, distances, relative_vectors, unit_vectors

__all__ = [
    "RANK_RTOL",
    "DEGENERATE_SV",
    "RigidityReport",
    "required_rank",
    "minimal_edge_count",
    "rigidity_matrix",
    "bearing_rigidity_matrix",
    "direction_matrices",
    "direction_singular_values",
    "degenerate_agents",
    "vertex_addition_order",
    "check_rigidity",
    "require_rigid",
]

RANK_RTOL = 1e-9  # singular values below RANK_RTOL * largest count as zero
DEGENERATE_SV = 1e-6  # an agent's smallest direction singular value below this is degenerate
ALWAYS_SVD_MAX_COLUMNS = 600  # m * n up to which we always report exact SVD ranks
SVD_MAX_COLUMNS = 3000  # beyond this a dense SVD takes minutes: refuse instead of guessing


@dataclass(frozen=True)
class RigidityReport:
    """What the checks found; `problems` is empty iff the shape is usable."""

    dims: int
    n_agents: int
    n_edges: int
    rank: int
    required_rank: int
    infinitesimally_rigid: bool
    minimally_rigid: bool
    bearing_kernel_dim: int
    bearing_rigid: bool
    degenerate_agents: list[int]  # 1-based ids
    min_direction_sv: float  # smallest over agents of their smallest direction singular value
    method: str  # "svd" or "vertex-addition"
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {
            "dims": self.dims,
            "agents": self.n_agents,
            "edges": self.n_edges,
            "rank": self.rank,
            "required_rank": self.required_rank,
            "infinitesimally_rigid": self.infinitesimally_rigid,
            "minimally_rigid": self.minimally_rigid,
            "bearing_kernel_dim": self.bearing_kernel_dim,
            "bearing_rigid": self.bearing_rigid,
            "degenerate_agents": list(self.degenerate_agents),
            "min_direction_singular_value": self.min_direction_sv,
            "method": self.method,
            "problems": list(self.problems),
        }


def required_rank(n_agents: int, dims: int) -> int:
    """Rank of R(z) for an infinitesimally rigid framework: mn - m(m+1)/2 (n >= m)."""
    if n_agents < dims:
        return n_agents * (n_agents - 1) // 2
    return dims * n_agents - dims * (dims + 1) // 2


def minimal_edge_count(n_agents: int, dims: int) -> int:
    """|E| of a minimally rigid framework: 2n - 3 in 2D, 3n - 6 in 3D."""
    return required_rank(n_agents, dims)


def rigidity_matrix(
    positions_m: np.ndarray, edges: np.ndarray, normalized: bool = False
) -> np.ndarray:
    """R(z) = D_z^T B^T, (E, mn); row k has z_k^T at the tail block and -z_k^T at the head.

    normalized=True uses zhat_k (same rank, scale-free singular values).
    """
    n, m = positions_m.shape
    z = unit_vectors(positions_m, edges) if normalized else relative_vectors(positions_m, edges)
    rows = np.arange(edges.shape[0])
    r = np.zeros((edges.shape[0], n, m))
    r[rows, edges[:, 0]] = z
    r[rows, edges[:, 1]] = -z
    return r.reshape(edges.shape[0], n * m)


def bearing_rigidity_matrix(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """R_B = D_{1/||z||} D_{P_zhat}^T B^T, (mE, mn): the Jacobian of the bearings zhat_k."""
    n, m = positions_m.shape
    zhat = unit_vectors(positions_m, edges)
    proj = np.eye(m)[None, :, :] - zhat[:, :, None] * zhat[:, None, :]
    proj = proj / distances(positions_m, edges)[:, None, None]
    rows = np.arange(edges.shape[0])
    rb = np.zeros((edges.shape[0], m, n, m))
    rb[rows, :, edges[:, 0], :] = proj
    rb[rows, :, edges[:, 1], :] = -proj
    return rb.reshape(edges.shape[0] * m, n * m)


def direction_matrices(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """G_i = sum over edges incident to i of zhat_k zhat_k^T, (n, m, m).

    G_i = M_i M_i^T for agent i's m x deg(i) matrix M_i of unit vectors: its eigenvalues are the
    squared singular values of M_i, so it decides degeneracy and the per-agent design.
    """
    n, m = positions_m.shape
    zhat = unit_vectors(positions_m, edges)
    outer = zhat[:, :, None] * zhat[:, None, :]
    g = np.zeros((n, m, m))
    np.add.at(g, edges[:, 0], outer)
    np.add.at(g, edges[:, 1], outer)
    return g


def direction_singular_values(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Smallest singular value of each agent's unit-vector matrix M_i, (n,); 0 if deg < m."""
    eig = np.linalg.eigvalsh(direction_matrices(positions_m, edges))
    return np.sqrt(np.clip(eig[:, 0], 0.0, None))


def degenerate_agents(
    positions_m: np.ndarray, edges: np.ndarray, tol: float = DEGENERATE_SV
) -> list[int]:
    """0-based agents whose incident directions do not span R^m."""
    return np.flatnonzero(direction_singular_values(positions_m, edges) < tol).tolist()


def vertex_addition_order(
    positions_m: np.ndarray, edges: np.ndarray, tol: float = DEGENERATE_SV
) -> list[int] | None:
    """An order certifying infinitesimal (distance and bearing) rigidity, or None.

    Seed: an edge in 2D, a non-collinear triangle in 3D. Then repeatedly add an agent with m
    edges to certified agents whose unit directions span R^m. O(E * deg) with a work queue.
    """
    n, m = positions_m.shape
    if n < m + 1:
        return None
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for tail, head in edges.tolist():
        nbrs[tail].append(head)
        nbrs[head].append(tail)
    seed = _seed(positions_m, edges, nbrs, m, tol)
    if seed is None:
        return None
    placed = np.zeros(n, dtype=bool)
    placed[seed] = True
    order = list(seed)
    queue = deque(j for s in seed for j in nbrs[s] if not placed[j])
    while queue:
        v = queue.popleft()
        if placed[v]:
            continue
        anchors = [j for j in nbrs[v] if placed[j]]
        if len(anchors) < m:
            continue
        dirs = positions_m[v] - positions_m[anchors]
        dirs = dirs / np.linalg.norm(dirs, axis=1)[:, None]
        if np.linalg.svd(dirs, compute_uv=False)[m - 1] < tol:
            continue
        placed[v] = True
        order.append(v)
        queue.extend(j for j in nbrs[v] if not placed[j])
    return order if len(order) == n else None


def _seed(
    positions_m: np.ndarray, edges: np.ndarray, nbrs: list[list[int]], m: int, tol: float
) -> list[int] | None:
    if m == 2:
        return [int(edges[0, 0]), int(edges[0, 1])] if len(edges) else None
    for a, b in edges.tolist():
        for c in set(nbrs[a]) & set(nbrs[b]):
            u = positions_m[b] - positions_m[a]
            w = positions_m[c] - positions_m[a]
            if np.linalg.norm(np.cross(u, w)) > tol * np.linalg.norm(u) * np.linalg.norm(w):
                return [a, b, int(c)]
    return None


def _null_dim(matrix: np.ndarray) -> int:
    if matrix.size == 0:
        return matrix.shape[1]
    sv = np.linalg.svd(matrix, compute_uv=False)
    rank = int(np.sum(sv > RANK_RTOL * sv[0])) if sv.size and sv[0] > 0 else 0
    return matrix.shape[1] - rank


def check_rigidity(positions_m: np.ndarray, edges: np.ndarray) -> RigidityReport:
    """All checks of the desired shape; never raises for a bad shape, lists the problems.

    positions_m (n, m) with m in (2, 3), distinct edge endpoints (validated by the scenario).
    """
    n, m = positions_m.shape
    e_count = int(edges.shape[0])
    need = required_rank(n, m)
    problems: list[str] = []
    shape_name = "collinear" if m == 2 else "coplanar"

    sv = direction_singular_values(positions_m, edges) if e_count else np.zeros(n)
    deg = degrees(n, edges)
    degenerate = np.flatnonzero(sv < DEGENERATE_SV).tolist()
    for i in degenerate:
        if deg[i] < m:
            problems.append(
                f"agent {i + 1}: only {deg[i]} incident edge(s); it needs {m} independent directions in {m}D"
            )
        else:
            problems.append(
                f"agent {i + 1}: its {deg[i]} incident directions are {shape_name} (smallest singular"
                f" value {sv[i]:.2e}); it needs {m} independent directions in {m}D"
            )

    order = None if m * n <= ALWAYS_SVD_MAX_COLUMNS else vertex_addition_order(positions_m, edges)
    if order is not None:
        method = "vertex-addition"
        rank = need
        bearing_dim = m + 1
    elif m * n <= SVD_MAX_COLUMNS:
        method = "svd"
        if e_count:
            rank = m * n - _null_dim(rigidity_matrix(positions_m, edges, normalized=True))
            bearing_dim = _null_dim(bearing_rigidity_matrix(positions_m, edges))
        else:
            rank, bearing_dim = 0, m * n
    else:
        raise RigidityError(
            f"cannot decide rigidity of {n} agents: no vertex-addition certificate exists and a"
            f" dense SVD of {m * n} columns is too large (limit {SVD_MAX_COLUMNS})"
        )

    inf_rigid = rank == need
    bearing_rigid = bearing_dim == m + 1
    minimal = inf_rigid and e_count == minimal_edge_count(n, m)
    if not inf_rigid:
        hint = (
            f" ({e_count} edges; at least {minimal_edge_count(n, m)} are needed)"
            if e_count < minimal_edge_count(n, m)
            else ""
        )
        problems.append(
            f"the desired shape is not infinitesimally rigid: rigidity matrix rank {rank},"
            f" needs {m}n - {m * (m + 1) // 2} = {need} for n = {n}{hint}"
        )
    if not bearing_rigid:
        problems.append(
            f"the desired shape is not infinitesimally bearing rigid: the bearing rigidity matrix"
            f" kernel has dimension {bearing_dim}, expected {m + 1} (translations and scaling)"
        )
    return RigidityReport(
        dims=m,
        n_agents=n,
        n_edges=e_count,
        rank=rank,
        required_rank=need,
        infinitesimally_rigid=inf_rigid,
        minimally_rigid=minimal,
        bearing_kernel_dim=bearing_dim,
        bearing_rigid=bearing_rigid,
        degenerate_agents=[i + 1 for i in degenerate],
        min_direction_sv=float(sv.min()) if sv.size else 0.0,
        method=method,
        problems=problems,
    )


def require_rigid(report: RigidityReport) -> None:
    """Raise RigidityError listing every problem of the report."""
    if report.problems:
        raise RigidityError("; ".join(report.problems))
