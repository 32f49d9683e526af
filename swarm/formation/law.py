"""The paper's control law, eq. (umis), per agent and for the whole formation.

Edge k = (tail i, head j), z_k = p_i - p_j, e_k = ||z_k|| - d_k(t):

    u_i = sum_{k: i tail} (-c e_k + mu_k) zhat_k + sum_{k: i head} (+c e_k + mu_tilde_k) zhat_k

The law is frame-covariant: body-frame relative vectors in, body-frame velocity out. This module
is the only implementation; agents, the one-process simulator and replay all call it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from swarm.errors import DesignError

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "agent_velocity",
    "agent_velocity_floats",
    "formation_velocities",
    "edge_errors",
    "mu_at",
    "norm",
    "TAIL",
    "HEAD",
]

TAIL = 1.0
HEAD = -1.0


def agent_velocity(
    z: np.ndarray,
    role_sign: np.ndarray,
    d: np.ndarray,
    mu: np.ndarray,
    gain: float,
) -> np.ndarray:
    """Velocity command of one agent.

    z:         (deg, m) z_k = p_tail - p_head of each incident edge, in the agent's frame, m
    role_sign: (deg,) +1 where the agent is the edge's tail, -1 where it is the head
    d:         (deg,) desired distances d_k(t), m
    mu:        (deg,) the agent's own parameter per edge (mu_k as tail, mu_tilde_k as head), m/s
    gain:      c
    Returns the (m,) velocity in the same frame as z, m/s.
    """
    import numpy as np  # here, not at the top: an agent's tick calls agent_velocity_floats only

    z = np.asarray(z, dtype=float)
    if z.ndim != 2:
        raise DesignError(f"z must be (deg, m), got shape {z.shape}")
    if z.shape[0] == 0:
        return np.zeros(z.shape[1])
    signs, ds, mus = (np.asarray(v, dtype=float).tolist() for v in (role_sign, d, mu))
    return np.array(agent_velocity_floats(z.tolist(), signs, ds, mus, float(gain)), dtype=float)


def norm(v: Sequence[float]) -> float:
    """Euclidean length of a short vector in plain floats."""
    total = 0.0
    for x in v:
        total += x * x
    return math.sqrt(total)


def agent_velocity_floats(
    z: Sequence[Sequence[float]],
    role_sign: Sequence[float],
    d: Sequence[float],
    mu: Sequence[float],
    gain: float,
) -> tuple[float, ...]:
    """agent_velocity in plain floats (its implementation: an agent has 2-6 edges of 2-3
    components, where numpy's per-call overhead is most of the cost). Same arguments as lists
    (z: one row per edge), the velocity as a tuple."""
    dims = len(z[0]) if len(z) else 0
    u = [0.0] * dims
    for zk, sign, dk, muk in zip(z, role_sign, d, mu, strict=True):
        length = norm(zk)
        if length <= 0.0:
            raise DesignError("two agents coincide: a relative vector has zero length")
        coeff = -gain * sign * (length - dk) + muk
        for j in range(dims):
            u[j] += coeff * (zk[j] / length)
    return tuple(u)


def edge_errors(p: np.ndarray, edges: np.ndarray, d: np.ndarray) -> np.ndarray:
    """e_k = ||p_tail - p_head|| - d_k for every edge; edges are 0-based (E, 2)."""
    import numpy as np

    z = p[edges[:, 0]] - p[edges[:, 1]]
    return np.linalg.norm(z, axis=1) - d


def formation_velocities(
    p: np.ndarray,
    edges: np.ndarray,
    d: np.ndarray,
    mu: np.ndarray,
    mu_tilde: np.ndarray,
    gain: float,
) -> np.ndarray:
    """Vectorized law for all agents: u = -c B D_zhat e + A(mu, mu_tilde) zhat.

    p: (n, m) positions; edges: (E, 2) 0-based (tail, head); d, mu, mu_tilde: (E,).
    Returns (n, m). Gives the same numbers as agent_velocity applied per agent.
    """
    import numpy as np

    tails, heads = edges[:, 0], edges[:, 1]
    z = p[tails] - p[heads]
    norm = np.linalg.norm(z, axis=1)
    if np.any(norm <= 0.0):
        raise DesignError("two agents coincide: a relative vector has zero length")
    zhat = z / norm[:, None]
    e = norm - d
    u = np.zeros_like(p, dtype=float)
    np.add.at(u, tails, ((-gain * e + mu)[:, None]) * zhat)
    np.add.at(u, heads, ((gain * e + mu_tilde)[:, None]) * zhat)
    return u


def mu_at(
    translation: np.ndarray,
    rotation: np.ndarray,
    scaling: np.ndarray,
    ds_dt: float,
    rotation_factor: float = 1.0,
) -> np.ndarray:
    """Total parameter mu(t) = mu_v + f(t) mu_omega + s'(t) mu_s (per unit ds/dt)."""
    return translation + rotation_factor * rotation + ds_dt * scaling
