"""Motion-parameter design: mu / mu_tilde per edge for a wanted translation, rotation and scaling.

At the desired shape (e = 0) the law gives u = T(zhat*) [mu; mu_tilde] (paper eq. T, with S1 the
tail and S2 the head indicator, docs/paper-notes.md item 1). A design is three parameter pairs,
one per motion component; the agents add them as mu(t) = mu_v + f(t) mu_omega + s'(t) mu_s
(law.mu_at).

Two methods that produce the same velocities (and, being minimum-norm, the same parameters):
- "kernel": the paper's spaces U, W, S from kernels of T-products with ker T projected out
  (docs/paper-notes.md items 1, 5). Dense linear algebra, O((mn)^3): up to a few hundred agents.
- "per_agent": T is block-diagonal by agent (docs/paper-notes.md item 6), so the minimum-norm
  solution of T x = u* is, for each agent i, x_i = M_i^T (M_i M_i^T)^-1 u_i* with M_i the
  m x deg(i) matrix of its unit vectors. One m x m solve per agent, O(n).

The wanted agent velocities are those of a rigid motion of the body frame O_b (at the centroid
of the desired shape, axes of the scenario): u_i* = v + w x r_i + s' r_i, r_i = p_i* - centroid.
The scaling parameters are per unit ds/dt. Explicit per-edge vectors (the paper's printed
mu_omega, mu_s) are accepted and checked: `produced_motion` tells what they do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import scipy.linalg

from swarm.errors import DesignError
from swarm.formation import law
from swarm.formation.graph import centroid_offsets, distances, incidence_matrix, unit_vectors
from swarm.formation.rigidity import DEGENERATE_SV, RANK_RTOL, direction_matrices
from swarm.formation.scaling import ds_of_t, rotation_factor

if TYPE_CHECKING:
    from swarm.formation.scenario import Scenario
    from swarm.messages import ScalingSpec

__all__ = [
    "Method",
    "COMPONENTS",
    "EdgeParameters",
    "Design",
    "RigidMotion",
    "MotionSpaces",
    "rigid_motion_velocities",
    "fit_rigid_motion",
    "produced_velocities",
    "produced_motion",
    "transfer_matrix",
    "motion_spaces",
    "solve_per_agent",
    "solve_kernel",
    "design_parameters",
    "design_formation",
]

Method = Literal["per_agent", "kernel"]
COMPONENTS = ("translation", "rotation", "scaling")
MOTION_RTOL = 1e-6  # explicit parameters must produce a rigid motion to this relative accuracy


@dataclass(frozen=True)
class EdgeParameters:
    """One motion component: mu (E,) acts at each edge's tail, mu_tilde (E,) at its head."""

    mu: np.ndarray
    mu_tilde: np.ndarray

    @property
    def stacked(self) -> np.ndarray:
        """[mu; mu_tilde], (2E,): the paper's parameter vector."""
        return np.concatenate([self.mu, self.mu_tilde])


@dataclass(frozen=True)
class RigidMotion:
    """u_i = v + w x r_i + s' r_i fitted to agent velocities; residual is the max misfit, m/s."""

    velocity_m_s: np.ndarray
    angular_velocity_rad_s: float | np.ndarray  # 2D: scalar (axis 1 toward axis 2); 3D: (3,)
    scale_rate_1_s: float
    residual_m_s: float


@dataclass(frozen=True)
class Design:
    """The per-edge parameters of every component and the motion they produce.

    translation, rotation: m/s for the motion below; scaling: per unit ds/dt (m).
    velocity_m_s / angular_velocity_rad_s: what translation + rotation produce at scale 1.
    sources: component -> "designed" or "explicit" (given in the scenario's [parameters]).
    """

    method: Method
    translation: EdgeParameters
    rotation: EdgeParameters
    scaling: EdgeParameters
    velocity_m_s: np.ndarray
    angular_velocity_rad_s: float | np.ndarray
    sources: dict[str, str] = field(default_factory=dict)

    def component(self, name: str) -> EdgeParameters:
        if name not in COMPONENTS:
            raise KeyError(name)
        return getattr(self, name)

    def mu_at(
        self, spec: ScalingSpec, t_s: float, compensated: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Total (mu(t), mu_tilde(t)) of every edge at mission time t_s (law.mu_at)."""
        ds = float(ds_of_t(spec, t_s))
        f = rotation_factor(spec, t_s, compensated)
        mu = law.mu_at(self.translation.mu, self.rotation.mu, self.scaling.mu, ds, f)
        mu_tilde = law.mu_at(
            self.translation.mu_tilde, self.rotation.mu_tilde, self.scaling.mu_tilde, ds, f
        )
        return mu, mu_tilde


@dataclass(frozen=True)
class MotionSpaces:
    """Orthonormal bases (2E, k) of ker T and of the paper's U, W, S (ker T projected out)."""

    kernel: np.ndarray
    translation: np.ndarray  # U
    rotation: np.ndarray  # W
    scaling: np.ndarray  # S

    def dims(self) -> dict[str, int]:
        return {
            "kernel": self.kernel.shape[1],
            "U": self.translation.shape[1],
            "W": self.rotation.shape[1],
            "S": self.scaling.shape[1],
        }


# --- rigid motions of the body frame --------------------------------------------------------


def _omega_cross(omega: float | np.ndarray, r: np.ndarray) -> np.ndarray:
    if r.shape[1] == 2:
        return float(omega) * np.stack([-r[:, 1], r[:, 0]], axis=1)
    return np.cross(np.broadcast_to(np.asarray(omega, dtype=float), r.shape), r)


def rigid_motion_velocities(
    positions_m: np.ndarray,
    velocity_m_s: np.ndarray | None = None,
    angular_velocity_rad_s: float | np.ndarray | None = None,
    scale_rate_1_s: float = 0.0,
) -> np.ndarray:
    """u_i* = v + w x r_i + s' r_i for the desired shape, (n, m), m/s."""
    r = centroid_offsets(np.asarray(positions_m, dtype=float))
    u = np.zeros_like(r)
    if velocity_m_s is not None:
        u += np.asarray(velocity_m_s, dtype=float)[None, :]
    if angular_velocity_rad_s is not None:
        u += _omega_cross(angular_velocity_rad_s, r)
    return u + scale_rate_1_s * r


def _motion_basis(r: np.ndarray) -> np.ndarray:
    """Columns (n*m, k): translations, rotations, scaling of the centred shape r."""
    n, m = r.shape
    cols = [np.tile(np.eye(m)[a], n) for a in range(m)]
    if m == 2:
        cols.append(_omega_cross(1.0, r).ravel())
    else:
        cols.extend(_omega_cross(np.eye(3)[a], r).ravel() for a in range(3))
    cols.append(r.ravel())
    return np.stack(cols, axis=1)


def fit_rigid_motion(positions_m: np.ndarray, velocities_m_s: np.ndarray) -> RigidMotion:
    """Least-squares (v, w, s') of agent velocities over the desired shape, and the misfit."""
    r = centroid_offsets(np.asarray(positions_m, dtype=float))
    m = r.shape[1]
    basis = _motion_basis(r)
    u = np.asarray(velocities_m_s, dtype=float).ravel()
    coef, *_ = np.linalg.lstsq(basis, u, rcond=None)
    residual = float(np.max(np.abs(basis @ coef - u))) if u.size else 0.0
    omega: float | np.ndarray = float(coef[m]) if m == 2 else coef[m : m + 3].copy()
    return RigidMotion(coef[:m].copy(), omega, float(coef[-1]), residual)


def produced_velocities(
    positions_m: np.ndarray, edges: np.ndarray, mu: np.ndarray, mu_tilde: np.ndarray
) -> np.ndarray:
    """Agent velocities T(zhat*) [mu; mu_tilde] at the desired shape: the law itself with e = 0."""
    return law.formation_velocities(
        positions_m,
        edges,
        distances(positions_m, edges),
        np.asarray(mu, float),
        np.asarray(mu_tilde, float),
        0.0,
    )


def produced_motion(
    positions_m: np.ndarray, edges: np.ndarray, params: EdgeParameters
) -> RigidMotion:
    """The rigid motion (and misfit) that a parameter pair produces at the desired shape."""
    return fit_rigid_motion(
        positions_m, produced_velocities(positions_m, edges, params.mu, params.mu_tilde)
    )


# --- the paper's method ---------------------------------------------------------------------


def transfer_matrix(positions_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """T(zhat) = [S1 D_zhat, S2 D_zhat], (mn, 2E): u = T [mu; mu_tilde] at e = 0."""
    n, m = positions_m.shape
    e_count = edges.shape[0]
    zhat = unit_vectors(positions_m, edges)
    t = np.zeros((n, m, 2 * e_count))
    k = np.arange(e_count)
    t[edges[:, 0], :, k] = zhat
    t[edges[:, 1], :, e_count + k] = zhat
    return t.reshape(n * m, 2 * e_count)


def _null(a: np.ndarray) -> np.ndarray:
    return scipy.linalg.null_space(a, rcond=RANK_RTOL)


def _project_out(space: np.ndarray, removed: np.ndarray) -> np.ndarray:
    """Orthonormal basis of P_removed^perp (space); `removed` has orthonormal columns."""
    if removed.shape[1]:
        space = space - removed @ (removed.T @ space)
    if not space.shape[1]:
        return space
    u, s, _ = np.linalg.svd(space, full_matrices=False)
    return u[:, s > 1e-8 * max(1.0, s[0])]


def motion_spaces(positions_m: np.ndarray, edges: np.ndarray) -> MotionSpaces:
    """ker T and the paper's U (eq. U), W (eq. W), S (eq. S), each with ker T projected out."""
    n, m = positions_m.shape
    e_count = edges.shape[0]
    t = transfer_matrix(positions_m, edges)
    b_bar = np.kron(incidence_matrix(n, edges), np.eye(m))  # (mn, mE)
    zhat = unit_vectors(positions_m, edges)
    bt_t = b_bar.T @ t  # (mE, 2E): relative velocities z-dot
    d_zhat = np.zeros((e_count * m, e_count))  # D_zhat, (mE, E)
    d_zhat[np.arange(e_count * m), np.repeat(np.arange(e_count), m)] = zhat.ravel()
    proj = np.eye(m)[None] - zhat[:, :, None] * zhat[:, None, :]
    d_proj = scipy.linalg.block_diag(*proj) if e_count else np.zeros((0, 0))  # D_{P_zhat}, (mE, mE)

    kernel = _null(t)
    u_space = _project_out(_null(bt_t), kernel)
    removed = np.concatenate([kernel, u_space], axis=1)
    w_space = _project_out(_null(d_zhat.T @ bt_t), removed)
    s_space = _project_out(_null(d_proj.T @ bt_t), removed)
    return MotionSpaces(kernel, u_space, w_space, s_space)


def solve_kernel(
    positions_m: np.ndarray,
    edges: np.ndarray,
    target_m_s: np.ndarray,
    basis: np.ndarray,
    what: str = "motion",
) -> EdgeParameters:
    """x in span(basis) with T x = target (n, m); DesignError if the target is not reachable."""
    t = transfer_matrix(positions_m, edges)
    u = np.asarray(target_m_s, dtype=float).ravel()
    coef, *_ = np.linalg.lstsq(t @ basis, u, rcond=None)
    x = basis @ coef
    miss = float(np.max(np.abs(t @ x - u))) if u.size else 0.0
    if miss > 1e-8 * max(1.0, float(np.max(np.abs(u)))):
        raise DesignError(
            f"the {what} is not reachable from the paper's spaces (misfit {miss:.3g} m/s)"
        )
    e_count = edges.shape[0]
    return EdgeParameters(x[:e_count], x[e_count:])


# --- the per-agent decomposition ------------------------------------------------------------


def solve_per_agent(
    positions_m: np.ndarray, edges: np.ndarray, target_m_s: np.ndarray
) -> EdgeParameters:
    """Minimum-norm mu, mu_tilde with T x = target (n, m), one m x m solve per agent."""
    g = direction_matrices(positions_m, edges)
    smallest = np.sqrt(np.clip(np.linalg.eigvalsh(g)[:, 0], 0.0, None))
    bad = np.flatnonzero(smallest < DEGENERATE_SV)
    if bad.size:
        names = ", ".join(str(i + 1) for i in bad[:10])
        raise DesignError(
            f"agent(s) {names}: incident directions do not span R^{positions_m.shape[1]};"
            " they cannot produce an arbitrary velocity"
        )
    y = np.linalg.solve(g, np.asarray(target_m_s, dtype=float)[:, :, None])[:, :, 0]
    zhat = unit_vectors(positions_m, edges)
    mu = np.einsum("km,km->k", zhat, y[edges[:, 0]])
    mu_tilde = np.einsum("km,km->k", zhat, y[edges[:, 1]])
    return EdgeParameters(mu, mu_tilde)


# --- designs --------------------------------------------------------------------------------


def design_parameters(
    positions_m: np.ndarray,
    edges: np.ndarray,
    *,
    velocity_m_s: np.ndarray | None = None,
    angular_velocity_rad_s: float | np.ndarray | None = None,
    method: Method = "per_agent",
) -> Design:
    """Minimum-norm parameters for a centroid velocity, an angular velocity and unit scale rate.

    positions_m (n, m): the desired shape p*; edges (E, 2) 0-based. The shape must be rigid and
    non-degenerate (validated by the scenario). velocity (m,) m/s in the body frame; angular
    velocity rad/s: 2D scalar, 3D (3,).
    """
    p = np.asarray(positions_m, dtype=float)
    m = p.shape[1]
    v = np.zeros(m) if velocity_m_s is None else np.asarray(velocity_m_s, dtype=float)
    if angular_velocity_rad_s is None:
        w: float | np.ndarray = 0.0 if m == 2 else np.zeros(3)
    else:
        w = (
            float(angular_velocity_rad_s)
            if m == 2
            else np.asarray(angular_velocity_rad_s, dtype=float)
        )
    targets = {
        "translation": rigid_motion_velocities(p, velocity_m_s=v),
        "rotation": rigid_motion_velocities(p, angular_velocity_rad_s=w),
        "scaling": rigid_motion_velocities(p, scale_rate_1_s=1.0),
    }
    if method == "per_agent":
        params = {name: solve_per_agent(p, edges, u) for name, u in targets.items()}
    elif method == "kernel":
        spaces = motion_spaces(p, edges)
        # The min-norm preimage of a rotation (scaling) may have a component along U, so solve
        # over U + W (U + S): the direct sum equals T^+ of the rigid motions asked for.
        bases = {
            "translation": spaces.translation,
            "rotation": np.concatenate([spaces.translation, spaces.rotation], axis=1),
            "scaling": np.concatenate([spaces.translation, spaces.scaling], axis=1),
        }
        params = {
            name: solve_kernel(p, edges, targets[name], bases[name], name) for name in COMPONENTS
        }
    else:
        raise DesignError(f"unknown design method {method!r} (per_agent or kernel)")
    return Design(
        method=method,
        translation=params["translation"],
        rotation=params["rotation"],
        scaling=params["scaling"],
        velocity_m_s=v,
        angular_velocity_rad_s=w,
        sources=dict.fromkeys(COMPONENTS, "designed"),
    )


def _check_explicit(name: str, motion: RigidMotion, positions_m: np.ndarray) -> None:
    """An explicit component must move the shape rigidly, and only in the way its name says."""
    r = centroid_offsets(positions_m)
    lever_m = float(np.max(np.linalg.norm(r, axis=1)))
    speed = (
        float(np.linalg.norm(motion.velocity_m_s))
        + float(np.linalg.norm(motion.angular_velocity_rad_s)) * lever_m
    )
    speed += abs(motion.scale_rate_1_s) * lever_m
    tol = MOTION_RTOL * max(speed, 1e-3)
    key = f"parameters.{name}"
    if motion.residual_m_s > tol:
        raise DesignError(
            f"{key}: the vectors do not move the shape rigidly (misfit {motion.residual_m_s:.3g} m/s):"
            " they would distort the formation"
        )
    omega_norm = float(np.linalg.norm(motion.angular_velocity_rad_s))
    if name in ("translation", "rotation") and abs(motion.scale_rate_1_s) * lever_m > tol:
        raise DesignError(
            f"{key}: the vectors scale the shape (ds/dt = {motion.scale_rate_1_s:.4g} 1/s); scaling"
            " belongs in [parameters.scaling] with the [scaling] signal"
        )
    if name == "translation" and omega_norm * lever_m > tol:
        raise DesignError(
            f"{key}: the vectors also rotate the shape (|w| = {omega_norm:.4g} rad/s)"
        )
    if name == "scaling":
        if abs(motion.scale_rate_1_s - 1.0) * lever_m > tol:
            raise DesignError(
                f"{key}: the vectors give ds/dt = {motion.scale_rate_1_s:.6g} 1/s; they must be per"
                " unit ds/dt (1.0)"
            )
        if float(np.linalg.norm(motion.velocity_m_s)) + omega_norm * lever_m > tol:
            raise DesignError(
                f"{key}: the vectors also translate or rotate the shape; they must only scale it"
            )


def design_formation(scenario: Scenario, method: Method = "per_agent") -> Design:
    """The scenario's design: designed components, replaced by its explicit [parameters].

    Explicit vectors are checked (DesignError names the key). The design's velocity and angular
    velocity are what the final parameters produce; a [motion] value that disagrees is an error.
    """
    try:
        return _design_formation(scenario, method)
    except DesignError as exc:
        if scenario.path is None:
            raise
        raise DesignError(f"{scenario.path}: {exc}") from None


def _design_formation(scenario: Scenario, method: Method) -> Design:
    p, edges = scenario.positions_m, scenario.edges
    designed = design_parameters(
        p,
        edges,
        velocity_m_s=scenario.velocity_m_s,
        angular_velocity_rad_s=scenario.angular_velocity_rad_s,
        method=method,
    )
    params = {name: designed.component(name) for name in COMPONENTS}
    sources = dict(designed.sources)
    for name, (mu, mu_tilde) in scenario.explicit_parameters.items():
        params[name] = EdgeParameters(
            np.asarray(mu, dtype=float), np.asarray(mu_tilde, dtype=float)
        )
        sources[name] = "explicit"
        _check_explicit(name, produced_motion(p, edges, params[name]), p)

    # What the final parameters do: the exact targets of designed components (a fit would add
    # rounding noise) plus the fitted motion of explicit ones.
    m = p.shape[1]
    velocity = np.zeros(m)
    omega: float | np.ndarray = 0.0 if m == 2 else np.zeros(3)
    if sources["translation"] == "designed":
        velocity = velocity + designed.velocity_m_s
    if sources["rotation"] == "designed":
        omega = omega + designed.angular_velocity_rad_s
    for name in ("translation", "rotation"):
        if sources[name] == "explicit":
            motion = produced_motion(p, edges, params[name])
            velocity = velocity + motion.velocity_m_s
            omega = omega + motion.angular_velocity_rad_s
    if m == 2:
        omega = float(omega)
    lever_m = max(float(np.max(np.linalg.norm(centroid_offsets(p), axis=1))), 1e-9)
    _agree("motion.velocity", scenario.velocity_m_s, velocity, 1.0, "m/s")
    _agree("motion.angular_velocity", scenario.angular_velocity_rad_s, omega, lever_m, "rad/s")
    return Design(
        method=method,
        translation=params["translation"],
        rotation=params["rotation"],
        scaling=params["scaling"],
        velocity_m_s=velocity,
        angular_velocity_rad_s=omega,
        sources=sources,
    )


def _agree(
    key: str,
    given: float | np.ndarray | None,
    produced: float | np.ndarray,
    lever_m: float,
    unit: str,
) -> None:
    if given is None:
        return
    diff = float(np.max(np.abs(np.asarray(given, dtype=float) - np.asarray(produced, dtype=float))))
    if diff * lever_m > 1e-6 * max(1.0, float(np.max(np.abs(np.asarray(produced)))) * lever_m):
        shown = np.round(np.asarray(produced, dtype=float), 6).tolist()
        raise DesignError(
            f"{key} = {np.asarray(given).tolist()} {unit} but the explicit [parameters] produce {shown}"
            f" {unit}: remove {key} or make them agree"
        )
