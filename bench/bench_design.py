"""Formation core: design time by method and fleet size, and one-process simulation speed.

- design, per-agent method (docs/paper-notes.md item 6): n = 100, 1,000, 10,000 agents (2D and 3D);
- design, the paper's kernel method: n = 25, 50, 100, ... doubling while a design stays under
  --kernel-limit seconds (the first size over the limit is reported and ends the series);
- rigidity check of the same frameworks (the scenario validation's cost);
- simulation speed (simulated seconds per wall second) for n = 4 (the paper's square), 100 and
  1,000 (Henneberg frameworks), continuous (DOP853, rtol 1e-10) and sampled (50 Hz ZOH).
Frameworks come from swarm.formation.graph.henneberg_framework (minimally rigid, fixed seeds); generation
time is not counted.

    python -m bench.bench_design [--agents 100,1000,10000] [--kernel-limit 60] [--sim-agents 4,100,1000]
                                 [--sim-seconds 10] [--json]
"""

from __future__ import annotations

import argparse
import sys
import time

from bench.common import emit, write_results
from swarm.formation.design import design_parameters
from swarm.formation.graph import henneberg_framework
from swarm.formation.rigidity import check_rigidity
from swarm.formation.scenario import bundled, henneberg_scenario_toml, load_scenario, parse_scenario
from swarm.formation.sim import simulate

__all__ = ["main", "time_design", "time_simulation"]


def time_design(n_agents: int, dims: int, method: str) -> dict:
    f = henneberg_framework(n_agents, dims, seed=1)
    omega = 0.05 if dims == 2 else [0.0, 0.0, 0.05]
    started = time.perf_counter()
    design_parameters(
        f.positions_m, f.edges, velocity_m_s=[1.0] + [0.0] * (dims - 1),
        angular_velocity_rad_s=omega, method=method,  # type: ignore[arg-type]
    )
    seconds = time.perf_counter() - started
    return {"agents": n_agents, "dims": dims, "method": method, "seconds": seconds}


def time_rigidity(n_agents: int, dims: int) -> dict:
    f = henneberg_framework(n_agents, dims, seed=1)
    started = time.perf_counter()
    report = check_rigidity(f.positions_m, f.edges)
    seconds = time.perf_counter() - started
    return {"agents": n_agents, "dims": dims, "method": f"rigidity ({report.method})", "seconds": seconds}


def time_simulation(n_agents: int, mode: str, seconds: float) -> dict:
    if n_agents == 4:
        scenario = load_scenario(bundled("paper_square.toml"))
    else:
        scenario = parse_scenario(
            henneberg_scenario_toml(
                n_agents, 2, 1, velocity_m_s=[1.0, 0.0], angular_velocity_rad_s=0.02,
                scaling={"kind": "sine", "amplitude": 0.1, "omega": 0.5}, perturbation_m=1.0,
            )
        )
    started = time.perf_counter()
    result = simulate(scenario, mode, duration_s=seconds)  # type: ignore[arg-type]
    wall_s = time.perf_counter() - started
    simulated = float(result.times_s[-1])
    return {
        "agents": n_agents,
        "mode": mode,
        "simulated_s": simulated,
        "wall_s": wall_s,
        "sim_s_per_wall_s": simulated / wall_s,
        "steady_state_max_abs_error_m": result.steady_state_max_abs_error_m(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm bench design", description=__doc__.split("\n")[0])
    p.add_argument("--agents", default="100,1000,10000", help="per-agent design sizes")
    p.add_argument("--kernel-start", type=int, default=25, help="first kernel-method size (doubles)")
    p.add_argument("--kernel-limit", type=float, default=60.0, help="stop the kernel series above this, s")
    p.add_argument("--sim-agents", default="4,100,1000", help="simulation sizes")
    p.add_argument("--sim-seconds", type=float, default=10.0, help="simulated seconds per run")
    p.add_argument("--json", action="store_true", help="one JSON object per configuration; write bench/results/design.json")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    rows: list[dict] = []

    def record(row: dict) -> dict:
        rows.append(row)
        emit(row, args.json)
        return row

    for dims in (2, 3):
        for n in (int(v) for v in args.agents.split(",")):
            record(time_design(n, dims, "per_agent"))
            record(time_rigidity(n, dims))
    for dims in (2, 3):
        n = args.kernel_start
        while True:
            row = record(time_design(n, dims, "kernel"))
            # Dense SVDs grow as (mn)^3: stop at the limit, or when the next size surely passes it
            # by far (no need to spend many minutes proving it).
            if row["seconds"] > args.kernel_limit or row["seconds"] * 8 > 4 * args.kernel_limit:
                break
            n *= 2
    for n in (int(v) for v in args.sim_agents.split(",")):
        for mode in ("continuous", "sampled"):
            record(time_simulation(n, mode, args.sim_seconds))
    if args.json:
        write_results("design", rows, "python -m bench.bench_design " + " ".join(sys.argv[1:] if argv is None else argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
