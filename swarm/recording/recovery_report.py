"""The re-formations of a run in its report (report.json "recovery"): the ground station's
switches and losses recorded on swarm/<fleet>/events (source "ground", kinds "lost", "back",
"reform"), and how the members of the last framework held their shape, from the truth.

The members' sub-shape error at a truth frame is the worst, over every pair of members, of
| |p_a - p_b| - S(t) |p*_a - p*_b| |, with the scenario's desired shape p* and scale S(t) = 1 +
s(t): the original desired distances among them, whatever edges they fly. It is taken over the
last WINDOW_S of the mission (not before the last switch). The rotation rate of the members is
the best-fit rotation of their pair vectors between frames over the same window, against the
design's (w, or w / S(t) without compensate_rotation: docs/paper-notes.md item 7).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from swarm.formation import scaling
from swarm.recording.rundata import RunData

__all__ = ["recovery_section", "recovery_lines", "WINDOW_S"]

WINDOW_S = 8.0


def _t(run: RunData, stamp_ns: int) -> float | None:
    if run.t0_ns is None or stamp_ns < run.t0_ns:
        return None
    return round((stamp_ns - run.t0_ns) / 1e9, 9)


def _members_hold(run: RunData, members: list[int], from_s: float) -> dict[str, Any] | None:
    from swarm.recording.report import _rotation_steps

    design = run.design
    if design is None or run.truth_t.size < 2:
        return None
    index = {ident: i for i, ident in enumerate(run.ids)}
    if any(a not in index for a in members) or len(members) < 2:
        return None
    t = run.truth_t
    end = float(t[-1])
    start = max(from_s, end - WINDOW_S)
    window = t >= start
    if np.count_nonzero(window) < 2:
        return None
    p_star = np.asarray(design.positions, dtype=float)
    pairs = list(itertools.combinations(members, 2))
    a = np.array([index[i] for i, _ in pairs])
    b = np.array([index[j] for _, j in pairs])
    z = run.truth_pos[window][:, a, :] - run.truth_pos[window][:, b, :]
    tw = t[window]
    d_star = np.linalg.norm(p_star[[i - 1 for i, _ in pairs]] - p_star[[j - 1 for _, j in pairs]], axis=1)
    scale = np.asarray(scaling.scale_of_t(design.scaling, tw), dtype=float).reshape(tw.shape)
    err = np.linalg.norm(z, axis=2) - scale[:, None] * d_star[None, :]
    worst = np.abs(err).max(axis=0)
    dims = design.dims
    steps = _rotation_steps(z, dims)
    dt = np.diff(tw)
    span = float(np.sum(dt))
    w = design.angular_velocity
    if dims == 2:
        nominal = float(w if not isinstance(w, list) else w[-1])
        measured = float(np.sum(steps) / span)
    else:
        nominal = float(np.linalg.norm(np.asarray(w, dtype=float)))
        measured = float(np.linalg.norm(np.sum(steps, axis=0) / span))
    mid = (scale[1:] + scale[:-1]) / 2.0
    factor = 1.0 if design.scale_compensated_rotation else 1.0 / mid
    expected = float(np.sum(nominal * factor * dt) / span)
    k = int(np.argmax(worst))
    return {
        "members": members,
        "from_s": float(tw[0]),
        "to_s": float(tw[-1]),
        "sub_shape_max_abs_error_m": float(worst.max()),
        "worst_pair": f"{pairs[k][0]}-{pairs[k][1]}",
        "pairs": len(pairs),
        "angular_velocity_rad_s": {
            "design": nominal,
            "expected_mean": expected,
            "measured": measured,
            "relative_error": abs(measured - expected) / abs(expected) if expected else None,
        },
    }


def recovery_section(run: RunData) -> dict[str, Any] | None:
    """report.json's "recovery" (None: no re-formation events recorded)."""
    ground = [ev for ev in run.events if ev.source == "ground" and ev.kind in ("lost", "back", "reform")]
    if not ground:
        return None
    switches, losses = [], []
    for ev in ground:
        if ev.kind == "reform":
            switches.append({
                "t_s": _t(run, ev.stamp_ns), "ok": ev.action == "switch", "switch_s": ev.switch_s,
                "agents": list(ev.agents), "edges": [list(e) for e in ev.edges],
                "added_edges": [list(e) for e in ev.added_edges], "config_id": ev.config_id,
                "detail": ev.detail,
            })
        else:
            losses.append({"t_s": _t(run, ev.stamp_ns), "kind": ev.kind, "agent": ev.agent, "detail": ev.detail})
    done = [s for s in switches if s["ok"] and s["switch_s"] is not None]
    last = done[-1] if done else None
    held = _members_hold(run, last["agents"], float(last["switch_s"])) if last is not None else None
    return {"switches": switches, "losses": losses, "members_after_last_switch": held}


def recovery_lines(section: dict[str, Any] | None) -> list[str]:
    """Summary lines of the recovery section."""
    if not section:
        return []
    lines = []
    for s in section["switches"]:
        when = f"t = {s['t_s']:.3f} s" if s["t_s"] is not None else "before t0"
        if s["ok"]:
            plus = f" (+{', '.join(f'{a}-{b}' for a, b in s['added_edges'])})" if s["added_edges"] else ""
            lines.append(
                f"re-formation at {when}: agents {','.join(map(str, s['agents']))} fly {len(s['edges'])}"
                f" edges{plus} from t = {s['switch_s']:.3f} s ({s['detail']})"
            )
        else:
            lines.append(f"re-formation refused at {when}: {s['detail']}")
    held = section.get("members_after_last_switch")
    if held:
        w = held["angular_velocity_rad_s"]
        rel = w["relative_error"]
        lines.append(
            f"members {','.join(map(str, held['members']))} over t = {held['from_s']:.2f}-{held['to_s']:.2f} s:"
            f" sub-shape max |e| {held['sub_shape_max_abs_error_m']:.4f} m (pair {held['worst_pair']}),"
            f" rotation {w['measured']:.5f} rad/s for {w['expected_mean']:.5f}"
            + (f" ({rel * 100:.2f}% off)" if rel is not None else "")
        )
    return lines
