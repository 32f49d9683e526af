"""The tables of the benchmarks: medians over repeats, summaries, markdown tables of the rows.

Rows are plain dicts (what `--json` prints and the results files hold); nothing here measures.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = [
    "faults_summary_rows",
    "faults_table",
    "fidelity_table",
    "get",
    "largest_ok",
    "median_row",
    "scale_table",
]


def get(d: dict[str, Any], *path: str) -> Any:
    """d[path[0]][path[1]]..., None where a level is missing or not a dict."""
    for key in path:
        if not isinstance(d, dict):
            return None
        d = d.get(key)  # type: ignore[assignment]
    return d



_MEDIAN_SKIP = {"agents", "rate_hz", "duration_s"}


def median_row(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The median over repeats of every numeric leaf (the first run's value for the rest)."""

    def merge(values: list[Any]) -> Any:
        first = values[0]
        if isinstance(first, dict):
            keys = dict.fromkeys(k for v in values if isinstance(v, dict) for k in v)
            return {k: merge([v.get(k) for v in values if isinstance(v, dict)]) for k in keys}
        nums = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
        if nums and len(nums) == len([v for v in values if v is not None]):
            return float(np.median(nums))
        return first

    out = {k: (runs[0][k] if k in _MEDIAN_SKIP else merge([r.get(k) for r in runs])) for k in runs[0]}
    out["failure"] = "; ".join(r["failure"] for r in runs if r.get("failure")) or None
    return out



def largest_ok(rows: list[dict[str, Any]]) -> dict[str, int | None]:
    """Per rate: the largest fleet that holds the rate and converges."""
    out: dict[str, int | None] = {}
    for rate in sorted({r["rate_hz"] for r in rows}, reverse=True):
        good = [r["agents"] for r in rows if r["rate_hz"] == rate and r["ok"]]
        out[f"{rate:g}"] = max(good) if good else None
    return out


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def scale_table(rows: list[dict[str, Any]]) -> str:
    """The scale rows as a markdown table (failures shortened to their first 120 characters)."""
    head = (
        "| agents | rate Hz | rate min / median Hz | deadline miss | latency p50 / p99 ms |"
        " data age p50 / p99 ms | CPU total % (per agent, plant, recorder) | RSS / PSS total MB |"
        " machine CPU % (other) | load 1m | recorder gaps | ss max abs e m (outside stalls) | ok |"
    )
    lines = [head, "|" + " --- |" * (head.count("|") - 1)]
    for r in rows:
        g = r.get
        cpu = g("cpu_percent") or {}
        failure = g("failure") or ""
        lines.append(
            f"| {g('agents')} | {g('rate_hz'):g} | {_fmt(g('rate_hz_min'))} / {_fmt(g('rate_hz_median'))}"
            f" | {_fmt(g('deadline_miss_ratio'), 2)} | {_fmt(get(r, 'latency_ms', 'p50'))} /"
            f" {_fmt(get(r, 'latency_ms', 'p99'))} | {_fmt(get(r, 'data_age_ms', 'p50'))} /"
            f" {_fmt(get(r, 'data_age_ms', 'p99'))} | {_fmt(g('cpu_percent_total'))}"
            f" ({_fmt(get(cpu, 'agent', 'median'))}, {_fmt(cpu.get('plant'))},"
            f" {_fmt(cpu.get('recorder'))}) | {_fmt(g('rss_mb_total'), 4)} / {_fmt(g('pss_mb_total'), 4)}"
            f" | {_fmt(g('machine_cpu_percent'))} ({_fmt(g('other_cpu_percent'))})"
            f" | {_fmt(get(r, 'load_avg_1m', 'median'))} | {_fmt(g('recorder_gaps'))}"
            f" | {_fmt(g('steady_state_max_abs_error_m'))} ({_fmt(g('steady_state_max_abs_error_m_outside_stalls'))})"
            f" | {_fmt(g('ok'))}"
            + (f" ({failure[:120]}{'...' if len(failure) > 120 else ''})" if failure else "")
            + " |"
        )
    return "\n".join(lines)


def fidelity_table(rows: list[dict[str, Any]]) -> str:
    """The fidelity rows as a markdown table."""
    lines = [
        "| mode | ss max abs e (m) | minus continuous (m) | edge-length diff max / steady max (m) |"
        " position diff max / steady max / rms (m) | initial offset (m) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        de = r.get("edge_length_diff_m") or {}
        dp = r.get("position_diff_m") or {}
        lines.append(
            f"| {r.get('label', r['mode'])} | {_fmt(r.get('steady_state_max_abs_error_m'))}"
            f" | {_fmt(r.get('steady_state_error_minus_continuous_m'))}"
            f" | {_fmt(de.get('max'))} / {_fmt(de.get('steady_max'))}"
            f" | {_fmt(dp.get('max'))} / {_fmt(dp.get('steady_max'))} / {_fmt(dp.get('rms'))}"
            f" | {_fmt(r.get('initial_offset_m'))} |"
        )
    return "\n".join(lines)


def faults_summary_rows(rows: list[dict[str, Any]], modes: Iterable[str]) -> list[dict[str, Any]]:
    """Per mode, the median over its valid steady-state repeats."""
    out = []
    for mode in modes:
        valid = [r for r in rows if r["kind"] == "steady_state" and r["mode"] == mode and r["valid"]]
        if not valid:
            continue
        med = {k: float(np.median([r[k] for r in valid])) for k in (
            "steady_state_max_abs_error_m", "rms_error_m", "p50_max_abs_error_m",
            "p90_max_abs_error_m", "data_age_ms_p50")}
        out.append({"kind": "summary", "mode": mode, "valid_runs": len(valid),
                    "runs": sum(r["kind"] == "steady_state" and r["mode"] == mode for r in rows), **med})
    return out


def faults_table(rows: list[dict[str, Any]]) -> str:
    """The summary rows of the faults benchmark as a markdown table."""
    lines = ["| mode (median of valid runs) | steady-state max abs e (m) | rms (m) |"
             " p50 / p90 max abs e (m) | data age p50 (ms) |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        if r["kind"] == "summary":
            lines.append(
                f"| {r['mode']} ({r['valid_runs']}/{r['runs']}) | {r['steady_state_max_abs_error_m']:.4f} | {r['rms_error_m']:.4f} |"
                f" {r['p50_max_abs_error_m']:.4f} / {r['p90_max_abs_error_m']:.4f} |"
                f" {r['data_age_ms_p50']:.1f} |"
            )
    return "\n".join(lines)
