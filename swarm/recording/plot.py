"""The paper's figure for a recorded run (matplotlib, Agg); `swarm plot` is swarm.commands.plot.

Four panels, all from the recording (swarm.recording.rundata reads it, report computes the edges):
1. trajectories in the scenario plane (x = north, y = east; 3D runs projected on it), start
   points (t = 0) marked 'x', and the desired shape dashed at two instants (the smallest and
   largest scale 1 + s(t) of the run; the final instant only without scaling), each fitted by
   a rotation and translation to where the formation actually was;
2. inter-agent distances ||z_k(t)|| against the desired d_k(t) = (1 + s(t)) d_k* (dashed);
3. the edge errors |e_k(t)| (log scale);
4. loop timing from the agents' control reports (period and data age), when recorded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarm.recording.report import Geometry, edge_geometry
from swarm.recording.rundata import RunData, load_run

__all__ = ["plot_run"]


def _fit(shape: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """shape moved by the rotation + translation that best matches actual (Kabsch)."""
    a = shape - shape.mean(axis=0)
    b = actual - actual.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.ones(a.shape[1])
    d[-1] = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag(d) @ u.T
    return a @ r.T + actual.mean(axis=0)


def _desired_ned(run: RunData) -> np.ndarray | None:
    design = run.design
    if design is None:
        return None
    p = np.asarray(design.positions, dtype=float)
    if design.dims == 3:
        # A scenario's z is up; the fleet flies the shape in NED (control.py), so mirror it.
        return np.column_stack([p[:, 0], p[:, 1], -p[:, 2]])
    return p[:, :2]


def _trajectories(ax, run: RunData, geo: Geometry | None) -> None:
    pos = run.truth_pos
    if pos.shape[0] == 0:
        ax.text(0.5, 0.5, "no ground truth recorded", ha="center", va="center")
        return
    colors = [f"C{i % 10}" for i in range(len(run.ids))]
    for i, ident in enumerate(run.ids):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=colors[i], lw=1.0, label=f"agent {ident}")
        ax.plot(pos[0, i, 0], pos[0, i, 1], "x", color=colors[i], ms=8, mew=2)
    desired = _desired_ned(run)
    design = run.design
    if desired is not None and design is not None and geo is not None:
        k_min, k_max = int(np.argmin(geo.scale)), int(np.argmax(geo.scale))
        instants = [(k_min, (0, (4, 3))), (k_max, (0, (1, 2)))]
        if geo.scale[k_max] - geo.scale[k_min] < 1e-9:
            instants = [(geo.t.size - 1, (0, (4, 3)))]  # one scale only: the final shape
        index = {ident: i for i, ident in enumerate(run.ids)}
        dims = desired.shape[1]
        for k, style in instants:
            fitted = _fit(geo.scale[k] * desired, pos[k][:, :dims])
            for edge in design.edges:
                a, b = fitted[index[edge.tail]], fitted[index[edge.head]]
                ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=1.0, ls=style)
            ax.plot([], [], color="k", ls=style, label=f"desired, scale {geo.scale[k]:.3f}")
    ax.set_xlabel("x = north (m)")
    ax.set_ylabel("y = east (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("trajectories (x: start)" + (" - N-E projection" if run.design and run.design.dims == 3 else ""))
    ax.legend(fontsize=7, loc="best")
    ax.grid(True, alpha=0.3)


def _distances(ax, run: RunData, geo: Geometry | None) -> None:
    if geo is None:
        ax.text(0.5, 0.5, "no design or truth: no distances", ha="center", va="center")
        return
    design = run.design
    assert design is not None
    for k, edge in enumerate(design.edges):
        c = f"C{k % 10}"
        ax.plot(geo.t, geo.lengths[:, k], color=c, lw=1.2, label=f"{edge.tail}-{edge.head}")
        ax.plot(geo.t, geo.desired[:, k], color=c, lw=1.0, ls="--")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (m)")
    ax.set_title("inter-agent distances ||z_k|| (dashed: desired d_k(t))")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, alpha=0.3)


def _errors(ax, run: RunData, geo: Geometry | None) -> None:
    if geo is None:
        ax.text(0.5, 0.5, "no design or truth: no errors", ha="center", va="center")
        return
    design = run.design
    assert design is not None
    floor = 1e-12
    for k, edge in enumerate(design.edges):
        ax.semilogy(
            geo.t, np.maximum(np.abs(geo.errors[:, k]), floor), lw=0.8, label=f"{edge.tail}-{edge.head}"
        )
    ax.semilogy(geo.t, np.maximum(np.abs(geo.errors).max(axis=1), floor), "k", lw=1.5, label="max")
    ax.axvline(geo.t[geo.steady][0], color="grey", ls=":", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|e_k| (m)")
    ax.set_title("edge errors |e_k| = | ||z_k|| - d_k(t) |")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(True, which="both", alpha=0.3)


def _timing(ax, run: RunData) -> None:
    if not run.loops:
        ax.text(
            0.5,
            0.5,
            "no control reports recorded\n(one-process simulation)",
            ha="center",
            va="center",
        )
        ax.set_title("loop timing")
        ax.set_axis_off()
        return
    for i, (ident, loop) in enumerate(sorted(run.loops.items())):
        t = np.asarray(loop.t_s, dtype=float)
        ok = np.isfinite(t)
        c = f"C{i % 10}"
        ax.plot(t[ok], np.asarray(loop.period_s)[ok] * 1e3, ".", ms=2, color=c, label=f"{ident} period")
        ax.plot(t[ok], np.asarray(loop.data_age_s)[ok] * 1e3, "-", lw=0.6, color=c, alpha=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("ms")
    ax.set_title("loop timing: period (dots), data age (lines)")
    ax.legend(fontsize=7, ncol=2, markerscale=4)
    ax.grid(True, alpha=0.3)


def _phase_marks(axes: list, run: RunData, geo: Geometry | None) -> None:
    """Phased missions: a vertical line at every switch, the morphs shaded, and on the error
    axis each phase's steady-state max |e|, speed and rotation rate (report.json "phases")."""
    from swarm.recording.phase_report import mission_of, phase_section

    mission = mission_of(run.design) if geo is not None else None
    if mission is None:
        return
    section = phase_section(run, mission)
    for ax in axes:
        for p in section["phases"]:
            if p["phase"]:
                ax.axvline(p["at_s"], color="k", ls="--", lw=0.9, alpha=0.7)
            if p["morph_s"]:
                ax.axvspan(p["at_s"], p["at_s"] + p["morph_s"], color="orange", alpha=0.12)
    ax = axes[-1]
    for p in section["phases"]:
        e = p.get("steady_state_max_abs_error_m")
        v = (p.get("centroid_speed_m_s") or {}).get("measured")
        w = (p.get("angular_velocity_rad_s") or {}).get("measured")
        text = f"phase {p['phase']}\n|e| {e:.2g} m" if e is not None else f"phase {p['phase']}"
        if v is not None and w is not None:
            text += f"\n{v:.3g} m/s\n{w:.3g} rad/s"
        ax.text(p["at_s"], 0.98, " " + text.replace("\n", "\n "), transform=ax.get_xaxis_transform(),
                va="top", ha="left", fontsize=7)


_EVENT_COLOURS = {"fault": "tab:red", "exit": "k", "respawn": "tab:blue", "recovered": "tab:green"}


def _event_marks(axes: list, run: RunData) -> None:
    """Fleet events (swarm/<fleet>/events: faults, deaths, respawns, recoveries): a dotted line
    at each, labelled on the error axis (report.json "faults" lists them)."""
    if run.t0_ns is None:
        return
    for ev in run.events:
        if ev.stamp_ns < run.t0_ns:
            continue
        t = (ev.stamp_ns - run.t0_ns) / 1e9
        colour = _EVENT_COLOURS.get(ev.kind, "tab:purple")
        for ax in axes:
            ax.axvline(t, color=colour, ls=":", lw=1.2, alpha=0.9)
        label = f"{ev.action or ev.kind} {ev.process}"
        axes[-1].text(t, 0.02, " " + label, transform=axes[-1].get_xaxis_transform(), rotation=90,
                      va="bottom", ha="right", fontsize=7, color=colour)


def plot_run(mcap_path: str | Path, png_path: str | Path, *, run: RunData | None = None) -> Path:
    """Write the run's figure to png_path (returns it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = run if run is not None else load_run(mcap_path)
    geo = edge_geometry(run)
    fig, axes = plt.subplots(2, 2, figsize=(13, 10))
    try:
        _trajectories(axes[0, 0], run, geo)
        _distances(axes[0, 1], run, geo)
        _errors(axes[1, 0], run, geo)
        _timing(axes[1, 1], run)
        _phase_marks([axes[0, 1], axes[1, 0]], run, geo)
        _event_marks([axes[0, 1], axes[1, 0]], run)
        name = run.design.scenario if run.design is not None else Path(mcap_path).name
        fig.suptitle(f"{name}: {len(run.ids)} agents")
        fig.tight_layout()
        out = Path(png_path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
    return out
