"""`swarm sim SCENARIO [--out DIR]`: one-process vectorized simulation, same law, same outputs.

swarm.formation.sim.simulate integrates the closed loop (pure); this front-end times it and
writes the run directory like a distributed run: truth sampled at 50 Hz into run.mcap on
swarm/<fleet>/plant/truth (TruthFrame, world NED; 2D at -altitude_m), the design on
swarm/<fleet>/ground/design, then report.json and formation.png built from the MCAP, and
logs/sim.log.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from swarm.clock import NS_PER_S, Clock, WallClock
from swarm.errors import SwarmError
from swarm.formation.design import design_formation
from swarm.formation.scenario import load_scenario, to_world_ned_m, velocity_to_world_ned_m_s
from swarm.formation.sim import SimResult, simulate
from swarm.messages import TruthFrame, TruthVehicle
from swarm.net import keys

__all__ = ["build_parser", "main", "write_run"]


def _truth_frames(result: SimResult, t0_ns: int) -> Iterator[tuple[int, TruthFrame]]:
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
    result: SimResult,
    out_dir: Path,
    *,
    fleet: str = "sim",
    clock: Clock | None = None,
    wall_s: float = 0.0,
) -> dict:
    """run.mcap, report.json, formation.png (and logs/sim.log) of a simulation; returns the report.

    wall_s: how long simulate() took, for the log line.
    """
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
        f" {result.times_s[-1]:g} s simulated in {wall_s:.3f} s wall,"
        f" steady-state max |e| {result.steady_state_max_abs_error_m():.3g} m\n"
    )
    return report


def build_parser() -> argparse.ArgumentParser:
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
    return parser


def main(argv: list[str]) -> int:
    """`swarm sim SCENARIO [--out DIR] [--duration S] [--mode continuous|sampled] [--rate HZ]
    [--measurement-age S] [--hold-lead F]`"""
    args = build_parser().parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        design = design_formation(scenario, method=args.method)
        started = time.perf_counter()
        result = simulate(
            scenario,
            args.mode,
            duration_s=args.duration,
            rate_hz=args.rate,
            measurement_age_s=args.measurement_age,
            hold_lead=args.hold_lead,
            design=design,
        )
        wall_s = time.perf_counter() - started
        out = args.out or Path("runs") / f"{scenario.name}-sim-{time.strftime('%Y%m%d-%H%M%S')}"
        report = write_run(result, out, fleet=keys.validate_fleet(args.fleet), wall_s=wall_s)
    except SwarmError as exc:
        print(f"swarm sim: {exc}", file=sys.stderr)
        return 2
    formation = report.get("formation", {})
    print(
        f"swarm sim: {scenario.name}, {scenario.n_agents} agents, {args.mode}, {result.times_s[-1]:g} s"
        f" in {wall_s:.2f} s wall; steady-state max |e| {result.steady_state_max_abs_error_m():.3g} m;"
        f" angular velocity {formation.get('angular_velocity_rad_s', {}).get('measured')} rad/s -> {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
