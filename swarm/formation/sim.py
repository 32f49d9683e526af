"""One-process vectorized simulation of a scenario with the same law as the agents.

Agents are single integrators, p_i' = u_i, with u from law.formation_velocities (the law is
frame-covariant, so simulating in the scenario frame equals every agent working in its own
body frame). Two modes:
- continuous: the closed loop as an ODE, scipy solve_ivp (DOP853, rtol = atol = 1e-10);
- sampled: what a real fleet does: each control tick (rate_hz) computes u from measurements
  `measurement_age_s` old and holds it (zero-order hold) while the plant integrates at
  250 Hz (an integer number of plant steps per tick). d(t) and mu(t) use the tick's time.
Pure: no clock, no I/O. `swarm sim` (swarm/commands/sim.py) times the call and writes the
run directory (run.mcap, report.json, formation.png) like for a distributed run.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.integrate import solve_ivp

from swarm.errors import SwarmError
from swarm.formation import law
from swarm.formation.design import Design, design_formation
from swarm.formation.scaling import scale_of_t
from swarm.formation.scenario import Scenario

__all__ = ["Mode", "SimResult", "simulate", "TRUTH_HZ", "PLANT_HZ"]

Mode = Literal["continuous", "sampled"]
TRUTH_HZ = 50.0
PLANT_HZ = 250.0
RTOL = 1e-10
ATOL_M = 1e-10


@dataclass(frozen=True)
class SimResult:
    """Samples at TRUTH_HZ: times_s (T,), positions_m / velocities_m_s (T, n, m), scenario frame."""

    scenario: Scenario
    design: Design
    mode: Mode
    times_s: np.ndarray
    positions_m: np.ndarray
    velocities_m_s: np.ndarray

    def desired_distances_m(self) -> np.ndarray:
        """d_k(t) = (1 + s(t)) d_k*, (T, E) (a phased mission: the pairs' distances in the
        desired shape of each instant, swarm.formation.phases)."""
        if self.scenario.phases:
            from swarm.formation.phases import desired_distances_m

            return desired_distances_m(self.scenario, self.scenario.edges, self.times_s)
        scale = np.asarray(scale_of_t(self.scenario.scaling, self.times_s), dtype=float)
        return scale.reshape(-1, 1) * self.scenario.desired_distances_m[None, :]

    def errors_m(self) -> np.ndarray:
        """e_k(t) = ||z_k(t)|| - d_k(t), (T, E)."""
        e = self.scenario.edges
        z = self.positions_m[:, e[:, 0]] - self.positions_m[:, e[:, 1]]
        return np.linalg.norm(z, axis=2) - self.desired_distances_m()

    def steady_state_max_abs_error_m(self, from_s: float | None = None) -> float:
        """max |e| over t >= from_s (default: the last half of the run)."""
        start = self.times_s[-1] / 2.0 if from_s is None else from_s
        return float(np.max(np.abs(self.errors_m()[self.times_s >= start])))


def _controller(
    scenario: Scenario, design: Design, lead_s: float = 0.0
) -> Callable[[float, np.ndarray], np.ndarray]:
    """u(t, p): the law with the scenario's d(t) and the design's mu(t)."""
    if scenario.phases:
        from swarm.formation.phases import phased_controller

        return phased_controller(scenario, design, lead_s)
    d_star = scenario.desired_distances_m
    edges, gain = scenario.edges, scenario.gain

    def velocities(t_s: float, p: np.ndarray) -> np.ndarray:
        mu, mu_tilde = design.mu_at(scenario.scaling, t_s, scenario.compensate_rotation)
        d = float(scale_of_t(scenario.scaling, t_s)) * d_star
        return law.formation_velocities(p, edges, d, mu, mu_tilde, gain)

    return velocities


def simulate(
    scenario: Scenario,
    mode: Mode = "continuous",
    *,
    duration_s: float | None = None,
    rate_hz: float | None = None,
    measurement_age_s: float = 0.0,
    hold_lead: float | None = None,
    design: Design | None = None,
    sample_hz: float = TRUTH_HZ,
) -> SimResult:
    """Simulate the scenario from its initial positions for duration_s (default the scenario's).

    rate_hz (sampled mode) defaults to the scenario's agents.rate_hz; measurement_age_s is how
    old the positions the controller sees are (sampled mode only); hold_lead (sampled, default
    the scenario's effective_hold_lead) is where in the period the law is evaluated, as the agents
    do: positions extrapolated there with the velocity being flown (not with a measurement age).
    """
    design = design if design is not None else design_formation(scenario)
    duration_s = scenario.duration_s if duration_s is None else float(duration_s)
    if duration_s <= 0:
        raise SwarmError(f"duration {duration_s} s must be > 0")
    if measurement_age_s < 0:
        raise SwarmError(f"measurement age {measurement_age_s} s must be >= 0")
    u_of = _controller(scenario, design)
    n, m = scenario.positions_m.shape
    times = np.arange(int(np.floor(duration_s * sample_hz + 1e-9)) + 1) / sample_hz
    if mode == "continuous":
        if measurement_age_s:
            raise SwarmError("--measurement-age needs --mode sampled")
        sol = solve_ivp(
            lambda t, y: u_of(t, y.reshape(n, m)).ravel(),
            (0.0, float(times[-1])),
            scenario.initial_positions_m.ravel(),
            method="DOP853",
            t_eval=times,
            rtol=RTOL,
            atol=ATOL_M,
        )
        if not sol.success:
            raise SwarmError(f"integration failed: {sol.message}")
        positions = sol.y.T.reshape(-1, n, m)
        velocities = np.stack([u_of(t, p) for t, p in zip(times, positions, strict=True)])
    elif mode == "sampled":
        rate = rate_hz or scenario.rate_hz
        lead = scenario.effective_hold_lead if hold_lead is None else hold_lead
        if scenario.phases and not measurement_age_s:  # phases switch on the tick, like the agents
            u_of = _controller(scenario, design, lead / rate)
        positions, velocities = _sampled(
            scenario,
            u_of,
            times,
            rate_hz or scenario.rate_hz,
            measurement_age_s,
            scenario.effective_hold_lead if hold_lead is None else hold_lead,
        )
    else:
        raise SwarmError(f"unknown mode {mode!r} (continuous or sampled)")
    return SimResult(scenario, design, mode, times, positions, velocities)


def _sampled(
    scenario: Scenario,
    u_of: Callable[[float, np.ndarray], np.ndarray],
    times: np.ndarray,
    rate_hz: float,
    age_s: float,
    hold_lead: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold at rate_hz; plant steps of 1 / (rate_hz * k), k = round(PLANT_HZ / rate_hz)."""
    if rate_hz <= 0:
        raise SwarmError(f"control rate {rate_hz} Hz must be > 0")
    substeps = max(1, round(PLANT_HZ / rate_hz))
    dt_s = 1.0 / (rate_hz * substeps)
    lag_steps = age_s / dt_s
    # Like an agent: extrapolate to the law's instant with the velocity being flown; an aged
    # measurement is the model of not extrapolating, so it has no lead.
    lead_s = hold_lead / rate_hz if age_s == 0 else 0.0
    # The plant's recent states, enough to look back age_s (linear between plant steps:
    # exact, velocities are constant within a step).
    history: deque[np.ndarray] = deque(maxlen=int(np.ceil(lag_steps)) + 2)
    p = scenario.initial_positions_m.copy()
    u = np.zeros_like(p)
    n_steps = int(np.ceil(times[-1] / dt_s - 1e-9))
    out_p = np.empty((len(times),) + p.shape)
    out_u = np.empty_like(out_p)
    next_sample = 0
    for step in range(n_steps + 1):
        t_s = step * dt_s
        history.append(p.copy())
        if step % substeps == 0:
            seen = _look_back(history, lag_steps, step)
            u = u_of(t_s + lead_s, seen + u * lead_s) if lead_s else u_of(t_s, seen)
        # Samples inside this plant step: exact, the velocity is constant over the step.
        while next_sample < len(times) and times[next_sample] < t_s + dt_s - 1e-12:
            out_p[next_sample] = p + u * (times[next_sample] - t_s)
            out_u[next_sample] = u
            next_sample += 1
        p = p + u * dt_s
    return out_p, out_u


def _look_back(history: deque[np.ndarray], lag_steps: float, step: int) -> np.ndarray:
    """The plant position lag_steps plant steps ago (before t = 0: the initial position)."""
    if lag_steps <= 0:
        return history[-1]
    back = min(lag_steps, float(step))
    whole = int(np.floor(back))
    frac = back - whole
    newer = history[-1 - whole]
    if frac == 0.0:
        return newer
    older = history[-2 - whole]
    return newer + frac * (older - newer)

