"""Time on a recorded run: a lockstep run's simulated time against wall time, and the
neighbour-state-to-setpoint latency of the control reports (overall, or split by host).

Both read the MCAP directly (swarm.recording.rundata's partial decoders), so a benchmark can
ask for them without building the whole report.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from swarm.messages import ClockSample, decode
from swarm.recording.mcap_io import iter_records
from swarm.recording.rundata import ControlHead, iter_control_heads

__all__ = ["control_latencies", "latency_by_host", "lockstep_summary"]


def lockstep_summary(mcap_path: str | Path) -> dict[str, Any] | None:
    """A lockstep run's sim time against wall time, from its swarm/<fleet>/clock samples
    (recorded with log_time = sim time, publish_time = wall receive time); None for a real-time
    run. real_time_factor = sim span / wall span from the first step to the last sample."""
    first: tuple[int, int] | None = None
    last: tuple[int, int] | None = None
    sample: ClockSample | None = None
    drops: set[int] = set()
    for rec in iter_records(mcap_path, lambda topic: topic.endswith("/clock")):
        try:
            sample = decode(rec.data, ClockSample)
        except Exception:  # counted as undecodable by the message table already
            continue
        drops.update(sample.dropped)
        if sample.step < 1:
            continue  # sim time still standing at its start: not part of the pace
        if first is None:
            first = (sample.stamp_ns, rec.publish_time_ns)
        last = (sample.stamp_ns, rec.publish_time_ns)
    if sample is None:
        return None
    sim_s = wall_s = 0.0
    if first is not None and last is not None:
        sim_s = (last[0] - first[0]) / 1e9
        wall_s = (last[1] - first[1]) / 1e9
    return {
        "period_s": sample.period_ns / 1e9,
        "speed": sample.speed,
        "steps": sample.step,
        "sim_span_s": sim_s,
        "wall_span_s": wall_s,
        "real_time_factor": sim_s / wall_s if wall_s > 0 else None,
        "dropped_vehicles": sorted(drops),
    }


def _mission_reports(mcap_path: str | Path) -> Iterator[ControlHead]:
    return (c for c in iter_control_heads(mcap_path) if c.t_s is not None and c.t_s >= 0)


def _latencies_ms(c: ControlHead) -> Iterator[tuple[int, float]]:
    """(neighbour id, latency ms) for each neighbour state the report used: (control instant +
    compute time) - the state's stamp."""
    sent_ns = c.stamp_ns + c.timing.compute_s * 1e9
    return ((nb.agent_id, (sent_ns - nb.stamp_ns) / 1e6) for nb in c.neighbours)


def _percentiles(values: list[float]) -> dict[str, Any]:
    arr = np.asarray(values, dtype=float)
    return {
        "p50": float(np.percentile(arr, 50)) if arr.size else None,
        "p99": float(np.percentile(arr, 99)) if arr.size else None,
        "n": int(arr.size),
    }


def control_latencies(mcap_path: str | Path) -> dict[str, Any]:
    """Neighbour-state-to-setpoint latency over the mission ({p50, p99, n} in ms), with the
    number of mission control reports and of those that held."""
    values: list[float] = []
    reports = holding = 0
    for c in _mission_reports(mcap_path):
        reports += 1
        holding += c.holding
        values.extend(lat for _nb, lat in _latencies_ms(c))
    return {**_percentiles(values), "reports": reports, "holding_reports": holding}


def latency_by_host(mcap_path: str | Path, host_of: dict[int, str]) -> dict[str, dict[str, Any]]:
    """control_latencies split by where the neighbour runs: `same_host` (the neighbour and the
    agent on one host) and `cross_host` (through two routers), each {p50, p99, n} in ms; a
    multi-host run's state latency (host_of: agent id -> host name)."""
    split: dict[str, list[float]] = {"same_host": [], "cross_host": []}
    for c in _mission_reports(mcap_path):
        if c.agent_id not in host_of:
            continue
        for nb, lat in _latencies_ms(c):
            if nb in host_of:
                split["same_host" if host_of[nb] == host_of[c.agent_id] else "cross_host"].append(lat)
    return {where: _percentiles(values) for where, values in split.items()}
