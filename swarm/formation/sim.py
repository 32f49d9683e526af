"""`swarm sim`: one-process vectorized simulation with the same law, and the same run directory.

Agents are single integrators, p_i' = u_i, with u from law.formation_velocities (the law is
frame-covariant, so simulating in the scenario frame equals every agent working in its own
body frame). Two modes:
- continuous: the closed loop as an ODE, scipy solve_ivp (DOP853, rtol = atol = 1e-10);
- sampled: what a real fleet does: each control tick (rate_hz) computes u from measurements
  `measurement_age_s` old and holds it (zero-order hold) while the plant integrates at
  250 Hz (an integer number of plant steps per tick). d(t) and mu(t) use the tick's time.
Truth is sampled at 50 Hz into run.mcap on swarm/<fleet>/plant/truth (TruthFrame, world NED;
2D at -altitude_m), with the design on swarm/<fleet>/ground/design, then report.json and
formation.png are built from the MCAP like for a distributed run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.integrate import solve_ivp

from swarm.clock import NS_PER_S, Clock, WallClock
from swarm.errors import SwarmError
from swarm.formation import law
from swarm.formation.design import Design, design_formation
from swarm.formation.scaling import scale_of_t
from swarm.formation.scenario import (
    Scenario,
    load_scenario,
    to_world_ned_m,
    velocity_to_world_ned_m_s,
)
from swarm.messages import TruthFrame, TruthVehicle
from swarm.net import keys

__all__ = ["Mode", "SimResult", "simulate", "write_run", "main", "TRUTH_HZ", "PLANT_HZ"]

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
    wall_s: float

    def desired_distances_m(self) -> np.ndarray:
        """d_k(t) = (1 + s(t)) d_k*, (T, E)."""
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


def _controller(scenario: Scenario, design: Design) -> Callable[[float, np.ndarray], np.ndarray]:
    """u(t, p): the law with the scenario's d(t) and the design's mu(t)."""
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
    started = time.perf_counter()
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
    return SimResult(
        scenario, design, mode, times, positions, velocities, time.perf_counter() - started
    )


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


# --- the run directory ----------------------------------------------------------------------


def _truth_frames(result: SimResult, t0_ns: int):
    scenario = result.scenario
    ned = to_world_ned_m(result.positions_m, scenario.altitude_m)
    vel = velocity_to_world_ned_m_s(result.velocities_m_s)
    yaw = scenario.headings_rad
    for k, t_s in enumerate(result.times_s):
        stamp_ns = t0_ns + int(round(t_s * NS_PER_S))
        vehicles = [
            TruthVehicle(
                id=i + 1,
                position=ned[k, i].tolist(),
                velocity=vel[k, i].tolist(),
                yaw=float(yaw[i]),
            )
            for i in range(scenario.n_agents)
        ]
        yield stamp_ns, TruthFrame(stamp_ns=stamp_ns, t=float(t_s), vehicles=vehicles)


def write_run(
    result: SimResult, out_dir: Path, *, fleet: str = "sim", clock: Clock | None = None
) -> dict:
    """run.mcap, report.json, formation.png (and logs/sim.log) of a simulation; returns the report."""
    from swarm.formation.plan import make_design_record
    from swarm.recording.mcap_io import RunWriter
    from swarm.recording.plot import plot_run
    from swarm.recording.report import build_report

    clock = clock or WallClock()
    out_dir = Path(out_dir)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    mcap_path = out_dir / "run.mcap"
    t0_ns = clock.now_ns()
    scenario = result.scenario
    record = make_design_record(scenario, result.design, fleet, stamp_ns=t0_ns)
    with RunWriter(mcap_path) as writer:
        writer.metadata(
            "scenario",
            {"toml": scenario.source_toml, "path": str(scenario.path or "")},
        )
        writer.metadata(
            "sim",
            {
                "mode": result.mode,
                "design_method": result.design.method,
                "duration_s": repr(float(result.times_s[-1])),
                "t0_ns": str(t0_ns),
            },
        )
        writer.write(keys.ground_design(fleet), record, t0_ns)
        for stamp_ns, frame in _truth_frames(result, t0_ns):
            writer.write(keys.plant_truth(fleet), frame, stamp_ns)
    report = build_report(mcap_path, scenario)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_run(mcap_path, out_dir / "formation.png")
    (out_dir / "logs" / "sim.log").write_text(
        f"scenario {scenario.name} ({scenario.path}), mode {result.mode}, {scenario.n_agents} agents,"
        f" {result.times_s[-1]:g} s simulated in {result.wall_s:.3f} s wall,"
        f" steady-state max |e| {result.steady_state_max_abs_error_m():.3g} m\n"
    )
    return report


def main(argv: list[str]) -> int:
    """`swarm sim SCENARIO [--out DIR] [--duration S] [--mode continuous|sampled] [--rate HZ]
    [--measurement-age S] [--hold-lead F]`"""
    parser = argparse.ArgumentParser(
        prog="swarm sim", description="One-process vectorized simulation."
    )
    parser.add_argument("scenario", type=Path, help="scenario TOML file")
    parser.add_argument(
        "--out", type=Path, default=None, help="run directory (default runs/<name>-sim-<time>)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="seconds (default: the scenario's)"
    )
    parser.add_argument("--mode", choices=("continuous", "sampled"), default="continuous")
    parser.add_argument(
        "--rate",
        type=float,
        default=None,
        help="control rate, Hz (sampled; default agents.rate_hz)",
    )
    parser.add_argument(
        "--measurement-age", type=float, default=0.0, help="age of measurements, s (sampled)"
    )
    parser.add_argument(
        "--hold-lead",
        type=float,
        default=None,
        help="fraction of the period the law is evaluated ahead (sampled; default agents.hold_lead)",
    )
    parser.add_argument(
        "--method", choices=("per_agent", "kernel"), default="per_agent", help="design method"
    )
    parser.add_argument("--fleet", default="sim", help="fleet name in the MCAP keys")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        design = design_formation(scenario, method=args.method)
        result = simulate(
            scenario,
            args.mode,
            duration_s=args.duration,
            rate_hz=args.rate,
            measurement_age_s=args.measurement_age,
            hold_lead=args.hold_lead,
            design=design,
        )
        out = args.out or Path("runs") / f"{scenario.name}-sim-{time.strftime('%Y%m%d-%H%M%S')}"
        report = write_run(result, out, fleet=keys.validate_fleet(args.fleet))
    except SwarmError as exc:
        print(f"swarm sim: {exc}", file=sys.stderr)
        return 2
    formation = report.get("formation", {})
    print(
        f"swarm sim: {scenario.name}, {scenario.n_agents} agents, {args.mode}, {result.times_s[-1]:g} s"
        f" in {result.wall_s:.2f} s wall; steady-state max |e| {result.steady_state_max_abs_error_m():.3g} m;"
        f" angular velocity {formation.get('angular_velocity_rad_s', {}).get('measured')} rad/s -> {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
