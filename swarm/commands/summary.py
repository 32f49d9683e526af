"""The summary `swarm run` prints from a run's report.json."""

from __future__ import annotations

from swarm.recording.event_report import fault_lines
from swarm.recording.safety_report import safety_lines

__all__ = ["summarise"]


def summarise(report: dict) -> list[str]:
    form = report.get("formation", {})
    loop = report.get("loop", {})
    ang = form.get("angular_velocity_rad_s", {})
    lines = [
        f"scenario {report.get('scenario')}  agents {report.get('agents')}  "
        f"duration {_fmt(report.get('duration_s'))} s",
        f"steady-state max |e| {_fmt(form.get('steady_state_max_abs_error_m'))} m  "
        f"rms {_fmt(form.get('rms_error_m'))} m  "
        f"settling {_fmt(form.get('settling_time_s'))} s",
    ]
    stalls = form.get("machine_stalls") or {}
    if stalls.get("count"):
        lines.append(
            f"machine stalls {stalls['count']} (longest {1e3 * stalls['longest_s']:.0f} ms): "
            f"max |e| {_fmt(stalls.get('steady_state_max_abs_error_m_outside'))} m outside them"
        )
    if ang:
        lines.append(
            f"angular velocity design {_fmt(ang.get('design'))} rad/s "
            f"(expected mean {_fmt(ang.get('expected_mean'))}), "
            f"measured {_fmt(ang.get('measured'))} rad/s"
        )
    if loop:
        lat = loop.get("latency_ms", {})
        lines.append(
            f"loop rate min {_fmt(loop.get('rate_hz_min'))} Hz, deadline misses "
            f"{_fmt(loop.get('deadline_miss_ratio'))}, latency p50 {_fmt(lat.get('p50'))} ms "
            f"p99 {_fmt(lat.get('p99'))} ms"
        )
    lockstep = report.get("lockstep")
    if lockstep:
        dropped = lockstep.get("dropped_vehicles") or []
        lines.append(
            f"lockstep: {lockstep.get('steps')} steps of {_fmt(lockstep.get('period_s'))} s, real-time factor"
            f" {_fmt(lockstep.get('real_time_factor'))} (sim {_fmt(lockstep.get('sim_span_s'))} s in wall"
            f" {_fmt(lockstep.get('wall_span_s'))} s)" + (f", dropped vehicles {dropped}" if dropped else "")
        )
    lines += fault_lines(report.get("faults"))
    guard = report.get("safety") or {}
    if guard.get("limit_m") is not None or guard.get("geofence"):  # a scenario with [safety]
        lines += safety_lines(guard)
    return lines


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return str(value)
