"""Fidelity: one scenario through `swarm sim` (continuous time), `swarm sim` sampled at the
control rate, and `swarm run` (real processes), each compared with the continuous-time run.

Every row goes through its own run directory (run.mcap -> report.json), so the steady-state
max |e| of each is computed by the same code (swarm.recording.report, truth over the last half of the
mission). The trajectory differences compare each recording's truth with the continuous-time
solution at the recording's own mission times (the reference is solved in-process with the
same swarm.formation.sim.simulate, sampled at 500 Hz and interpolated with its velocities):
- edge lengths: max over time and edges of | ||z_k|| - ||z_k||_continuous | (frame-free);
- positions: max / rms over time and agents of ||p_i - p_i,continuous|| in the scenario frame
  (x = north, y = east; the plant starts each vehicle at the scenario's initial position, so
  the frames agree; `initial_offset_m` shows how well: where the vehicles hovered when the
  mission started, against the scenario's initial positions).
With distributed runs there is one more row: `swarm sim` sampled with the runs' median data
age as the measurement age (not extrapolated, unlike the agents), the simplest model of what
the run adds to sampling. With --repeat N > 1 there are N run rows and their median row.

    swarm bench fidelity [--scenario scenarios/paper_square.toml] [--rate 50] [--duration 20]
                         [--repeat 1] [--no-run] [--json]
Writes bench/results/fidelity.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import PY, REPO, RESULTS, emit, stop_on_sigterm, write_rows
from bench.fleet import run_fleet, scenario_text
from bench.tables import fidelity_table, median_row

__all__ = ["main", "bench_fidelity", "REQUIRED_KEYS"]

REFERENCE_HZ = 500.0
REQUIRED_KEYS = (
    "mode",
    "rate_hz",
    "steady_state_max_abs_error_m",
    "edge_length_diff_m",
    "position_diff_m",
)


def _sim(scenario: Path, out: Path, mode: str, rate_hz: float, duration_s: float, age_s: float = 0.0) -> None:
    argv = [PY, "-m", "swarm", "sim", str(scenario), "--out", str(out), "--mode", mode]
    argv += ["--duration", f"{duration_s!r}"]
    if mode == "sampled":
        argv += ["--rate", f"{rate_hz!r}", "--measurement-age", f"{age_s!r}"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"`swarm sim` failed ({done.returncode}): {done.stderr.strip()}")


class _Reference:
    """The continuous-time solution, interpolated (cubic Hermite with its velocities)."""

    def __init__(self, scenario, duration_s: float) -> None:
        from scipy.interpolate import CubicHermiteSpline

        from swarm.formation.sim import simulate

        res = simulate(scenario, "continuous", duration_s=duration_s, sample_hz=REFERENCE_HZ)
        n, m = res.positions_m.shape[1:]
        self.t_end = float(res.times_s[-1])
        self.spline = CubicHermiteSpline(
            res.times_s, res.positions_m.reshape(len(res.times_s), n * m),
            res.velocities_m_s.reshape(len(res.times_s), n * m),
        )
        self.shape = (n, m)

    def at(self, t_s: np.ndarray) -> np.ndarray:
        return self.spline(t_s).reshape((len(t_s),) + self.shape)


def _scenario_frame(truth_ned: np.ndarray, dims: int, altitude_m: float) -> np.ndarray:
    """World NED (K, n, 3) -> scenario coordinates (K, n, dims) (inverse of to_world_ned_m)."""
    if dims == 2:
        return truth_ned[..., :2]
    out = truth_ned.copy()
    out[..., 2] = -truth_ned[..., 2] - altitude_m
    return out


def compare(mcap: Path, scenario, ref: _Reference) -> dict[str, Any]:
    """Edge-length and position differences of a recording's truth from the reference."""
    from swarm.recording.rundata import load_run

    run = load_run(mcap)
    t = run.truth_t
    keep = (t >= 0.0) & (t <= ref.t_end)
    t = t[keep]
    if t.size == 0:
        return {"edge_length_diff_m": None, "position_diff_m": None, "truth_frames": 0}
    index = {ident: i for i, ident in enumerate(run.ids)}
    order = [index[i + 1] for i in range(scenario.n_agents)]
    pos = _scenario_frame(run.truth_pos[keep][:, order, :], scenario.dims, scenario.altitude_m)
    ref_pos = ref.at(t)
    tails, heads = scenario.edges[:, 0], scenario.edges[:, 1]
    lengths = np.linalg.norm(pos[:, tails] - pos[:, heads], axis=2)
    ref_lengths = np.linalg.norm(ref_pos[:, tails] - ref_pos[:, heads], axis=2)
    de = np.abs(lengths - ref_lengths)
    dp = np.linalg.norm(pos - ref_pos, axis=2)
    steady = t >= t[0] + (t[-1] - t[0]) / 2.0
    return {
        "truth_frames": int(t.size),
        "edge_length_diff_m": {
            "max": float(de.max()),
            "steady_max": float(de[steady].max()),
            "rms": float(np.sqrt(np.mean(de**2))),
        },
        "position_diff_m": {
            "max": float(dp.max()),
            "steady_max": float(dp[steady].max()),
            "rms": float(np.sqrt(np.mean(dp**2))),
        },
        "initial_offset_m": _initial_offset_m(mcap, scenario),
    }


def _initial_offset_m(mcap: Path, scenario) -> float | None:
    """max over agents of the horizontal distance between where the vehicles were at the start
    command (the last truth frame before t0) and the scenario's initial positions."""
    from swarm.messages import TruthFrame, decode
    from swarm.recording.mcap_io import iter_records

    before = None
    for rec in iter_records(mcap, lambda topic: topic.endswith("/plant/truth")):
        frame = decode(rec.data, TruthFrame)
        if frame.t is None or frame.t < 0:
            before = frame
        elif before is not None:
            break
    if before is None:  # a simulation starts at t = 0 exactly: the first frame is the start
        return 0.0
    by_id = {v.id: v.position for v in before.vehicles}
    if sorted(by_id) != list(range(1, scenario.n_agents + 1)):
        return None
    start = np.array([by_id[i + 1][:2] for i in range(scenario.n_agents)])
    return float(np.max(np.linalg.norm(start - scenario.initial_positions_m[:, :2], axis=1)))


def _row(mode: str, label: str, rate_hz: float | None, out: Path, scenario, ref: _Reference) -> dict[str, Any]:
    report = json.loads((out / "report.json").read_text())
    form = report["formation"]
    row: dict[str, Any] = {
        "benchmark": "fidelity",
        "scenario": scenario.name,
        "mode": mode,
        "label": label,
        "rate_hz": rate_hz,
        "steady_state_max_abs_error_m": form["steady_state_max_abs_error_m"],
        "rms_error_m": form["rms_error_m"],
        # outside the 0.3 s after each machine stall (swarm.recording.report formation.machine_stalls)
        "steady_state_max_abs_error_m_outside_stalls": (form.get("machine_stalls") or {}).get(
            "steady_state_max_abs_error_m_outside"
        ),
        "machine_stalls": (form.get("machine_stalls") or {}).get("count"),
        "settling_time_s": form["settling_time_s"],
        "angular_velocity_measured_rad_s": form["angular_velocity_rad_s"]["measured"],
        "duration_s": report["duration_s"],
    }
    row.update(compare(out / "run.mcap", scenario, ref))
    return row


def bench_fidelity(
    scenario_path: Path,
    rate_hz: float,
    duration_s: float | None = None,
    *,
    with_run: bool = True,
    repeat: int = 1,
    runs_dir: Path | None = None,
    emit_json: bool | None = None,
) -> list[dict[str, Any]]:
    """The fidelity rows (continuous, sampled, run, sampled + the run's data age)."""
    from swarm.formation.scenario import load_scenario

    base_scenario = load_scenario(scenario_path)
    duration_s = float(duration_s if duration_s is not None else base_scenario.duration_s)
    keep = runs_dir is not None
    base = Path(runs_dir) if keep else Path(tempfile.mkdtemp(prefix="bench_fidelity_"))
    base.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []

    def add(row: dict[str, Any]) -> None:
        err = row.get("steady_state_max_abs_error_m")
        cont_err = (rows[0] if rows else row).get("steady_state_max_abs_error_m")
        row["steady_state_error_minus_continuous_m"] = (
            err - cont_err if err is not None and cont_err is not None else None
        )
        rows.append(row)
        if emit_json is not None:
            emit(row, emit_json)

    try:
        path = base / "scenario.toml"
        path.write_text(scenario_text(
            base_scenario.n_agents, rate_hz, duration_s, formation=str(scenario_path.resolve())
        ))
        scenario = load_scenario(path)
        ref = _Reference(scenario, duration_s)
        cont = base / "sim_continuous"
        _sim(path, cont, "continuous", rate_hz, duration_s)
        add(_row("sim_continuous", "swarm sim (continuous time)", None, cont, scenario, ref))
        sampled = base / "sim_sampled"
        _sim(path, sampled, "sampled", rate_hz, duration_s)
        add(_row("sim_sampled", f"swarm sim sampled at {rate_hz:g} Hz", rate_hz, sampled, scenario, ref))
        if with_run:
            runs = []
            for k in range(1, repeat + 1):
                out = base / f"run{k}"
                run = run_fleet(path, scenario.n_agents, duration_s, out,
                                fleet=f"bf{uuid.uuid4().hex[:8]}")
                label = f"swarm run (processes) at {rate_hz:g} Hz" + (f", run {k}/{repeat}" if repeat > 1 else "")
                if not (out / "report.json").exists():
                    add({"benchmark": "fidelity", "mode": "run", "label": label, "rate_hz": rate_hz,
                         "failure": run.failure or "no report"})
                    continue
                row = _row("run", label, rate_hz, out, scenario, ref)
                loop = run.report.get("loop", {})
                row.update({
                    "rate_hz_min": loop.get("rate_hz_min"),
                    "deadline_miss_ratio": loop.get("deadline_miss_ratio"),
                    "data_age_ms": loop.get("data_age_ms"),
                    "cpu_percent_total": run.window.get("cpu_percent_total"),
                    "load_avg_1m": {"at_start": run.load_at_start, **(run.window.get("load_avg_1m") or {})},
                    "failure": run.failure or None,
                })
                add(row)
                runs.append(row)
            if len(runs) > 1:
                med = median_row(runs)
                med.update({"mode": "run_median", "label": f"swarm run at {rate_hz:g} Hz, median of {len(runs)}",
                            "runs": len(runs)})
                add(med)
            ages = [r["data_age_ms"]["p50"] for r in runs if (r.get("data_age_ms") or {}).get("p50")]
            if ages:
                age_ms = float(np.median(ages))
                aged = base / "sim_sampled_aged"
                _sim(path, aged, "sampled", rate_hz, duration_s, age_ms / 1e3)
                row = _row("sim_sampled_aged",
                           f"swarm sim sampled at {rate_hz:g} Hz, measurements {age_ms:.1f} ms old"
                           " (the run's median data age, not extrapolated)", rate_hz, aged, scenario, ref)
                row["measurement_age_ms"] = age_ms
                add(row)
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="swarm bench fidelity", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", type=Path, default=REPO / "scenarios" / "paper_square.toml")
    p.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (sampled and run)")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    p.add_argument("--no-run", action="store_true", help="only the two simulations")
    p.add_argument("--repeat", type=int, default=1, help="distributed runs (with a median row)")
    p.add_argument("--keep-runs", type=Path, default=None, help="keep the run directories here")
    p.add_argument("--results", type=Path, default=RESULTS / "fidelity.json", help="results file")
    p.add_argument("--json", action="store_true", help="one JSON object per configuration")
    args = p.parse_args(argv)
    sys.setswitchinterval(0.0005)
    stop_on_sigterm()
    rows = bench_fidelity(
        args.scenario, args.rate, args.duration, with_run=not args.no_run, repeat=args.repeat,
        runs_dir=args.keep_runs, emit_json=True if args.json else None,
    )
    write_rows(args.results, rows, "swarm bench fidelity " + " ".join(argv))
    if not args.json:
        print(fidelity_table(rows))
        print(f"results: {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
