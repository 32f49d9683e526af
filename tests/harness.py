"""A real multi-process fleet for tests: the SITL plant, n agent processes, and a ground side.

    with FleetHarness(procs, scenario=path) as run:       # procs: the procs fixture (support.Procs)
        run.start_plant(); run.start_agents()
        run.wait_state("waiting_config")
        run.upload()                                      # configurations from swarm.formation.plan
        run.takeoff()                                     # arm, OFFBOARD, climb: "ready"
        t0 = run.start()                                  # start(t0) for every agent
        run.wait_mission_time(20.0)
        metrics = formation_metrics(run.truth(), run.edges(), run.scaling(), t0, (10, 20))

The harness process holds one Zenoh session (peer, loopback scouting, like every component) and
records the plant's truth, the agents' control reports and statuses as raw payloads from
callbacks (decoded on demand). Every child is started through Procs, in its own process group,
so a failing test still kills all of them. Ports come from support.free_port_base.
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from support import PY, free_port_base, new_fleet, wait_for

from swarm.errors import WireError
from swarm.formation import scaling
from swarm.messages import (
    AgentConfig,
    AgentState,
    AgentStatus,
    CommandAck,
    ConfigAck,
    ControlReport,
    FleetCommand,
    ScalingSpec,
    TruthFrame,
    decode,
)
from swarm.net import keys, transport
from swarm.recording import report

__all__ = [
    "FleetHarness",
    "FormationMetrics",
    "formation_metrics",
    "max_edge_errors",
    "fleet_mission_clock",
    "stall_intervals",
    "plan_configs",
    "design_angular_velocity",
    "edge_list",
]


def design_angular_velocity(scenario: Path) -> float:
    """The 2D angular velocity the scenario's parameters produce at scale 1 (rad/s)."""
    from swarm.formation.design import design_formation
    from swarm.formation.scenario import load_scenario

    return float(design_formation(load_scenario(scenario)).angular_velocity_rad_s)


def plan_configs(scenario: Path, fleet: str, config_id: int = 1) -> dict[int, AgentConfig]:
    """The per-agent configurations the ground station would upload (formation core)."""
    from swarm.formation.design import design_formation
    from swarm.formation.plan import make_agent_configs
    from swarm.formation.scenario import load_scenario

    scn = load_scenario(scenario)
    return dict(make_agent_configs(scn, design_formation(scn), fleet, config_id))


def edge_list(configs: dict[int, AgentConfig]) -> list[tuple[int, int, int, float]]:
    """(edge id, tail, head, d*) of the whole formation, from the agents' shares."""
    seen: dict[int, tuple[int, int, int, float]] = {}
    for cfg in configs.values():
        for e in cfg.edges:
            seen[e.edge] = (e.edge, e.tail, e.head, e.d_star_m)
    return [seen[k] for k in sorted(seen)]


class FleetHarness:
    """Plant + agents + a recording ground side, for one fleet name and one set of ports."""

    def __init__(
        self,
        procs: Any,
        *,
        scenario: Path | None,
        configs: dict[int, AgentConfig] | None = None,
        fleet: str | None = None,
        agent_args: Iterable[str] = (),
        plant_args: Iterable[str] = (),
        zenoh: transport.ZenohOptions | None = None,
    ) -> None:
        self.procs = procs
        self.scenario = Path(scenario) if scenario is not None else None
        self.fleet = fleet or new_fleet("h")
        self._configs = configs
        self.agent_args = list(agent_args)
        self.plant_args = list(plant_args)
        self.zenoh = zenoh or transport.ZenohOptions()
        self.agent_base = 0
        self.plant_base = 0
        self.plant: Any = None
        self.agents: dict[int, Any] = {}
        self.t0_ns: int | None = None
        self.session: Any = None
        self._lock = threading.Lock()
        self._truth: list[bytes] = []
        self._controls: list[bytes] = []
        self._states: list[bytes] = []
        self._statuses: dict[int, AgentStatus] = {}
        self._status_log: list[AgentStatus] = []
        self._subs: list[Any] = []
        self._counter = transport.DropCounter()

    # --- context ---------------------------------------------------------------------------------

    def __enter__(self) -> FleetHarness:
        self.session = transport.open_session(self.zenoh)
        s = self.session
        self._subs = [
            s.declare_subscriber(keys.plant_truth(self.fleet), self._on_truth),
            s.declare_subscriber(keys.all_agent_controls(self.fleet), self._on_control),
            s.declare_subscriber(keys.all_agent_status(self.fleet), self._on_status),
            s.declare_subscriber(keys.all_agent_states(self.fleet), self._on_state),
        ]
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        for proc in [*self.agents.values(), self.plant]:
            if proc is not None:
                self.procs.stop(proc)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # already closed with the session
                pass
        self._subs = []
        if self.session is not None:
            try:
                self.session.close()
            except Exception as exc:  # zenoh: "close operation timed out" on a starved machine
                print(f"harness: closing the zenoh session: {exc}")
            self.session = None

    # --- callbacks: store raw bytes only ---------------------------------------------------------

    def _on_truth(self, sample: Any) -> None:
        self._truth.append(sample.payload.to_bytes())

    def _on_control(self, sample: Any) -> None:
        self._controls.append(sample.payload.to_bytes())

    def _on_state(self, sample: Any) -> None:
        self._states.append(sample.payload.to_bytes())

    def _on_status(self, sample: Any) -> None:
        try:
            st = decode(sample.payload.to_bytes(), AgentStatus)
        except Exception:
            self._counter.count("AgentStatus")
            return
        with self._lock:
            self._statuses[st.agent_id] = st
            self._status_log.append(st)

    # --- processes -------------------------------------------------------------------------------

    @property
    def configs(self) -> dict[int, AgentConfig]:
        if self._configs is None:
            assert self.scenario is not None, "configs or a scenario are needed"
            self._configs = plan_configs(self.scenario, self.fleet)
        return self._configs

    @property
    def ids(self) -> list[int]:
        return sorted(self.configs)

    def start_plant(self, extra: Iterable[str] = ()) -> None:
        n = len(self.ids)
        self.agent_base = free_port_base(n)
        self.plant_base = free_port_base(n)
        argv = [
            PY, "-m", "sitl_plant", "--vehicles", str(n), "--fleet", self.fleet, "--gcs-port", "0",
            *(["--scenario", str(self.scenario)] if self.scenario is not None else []),
            "--agent-port-base", str(self.agent_base), "--plant-port-base", str(self.plant_base),
            *self.plant_args, *extra, *self.zenoh.to_argv(),
        ]
        self.plant = self.procs.start("plant", argv)
        wait_for(
            lambda: "PLANT_READY" in self.procs.log("plant") or self.plant.poll() is not None,
            60, "the plant to bind its ports",
        )
        assert self.plant.poll() is None, self.procs.log("plant")

    def agent_argv(self, agent_id: int) -> list[str]:
        return [
            PY, "-m", "agent_proc", "--fleet", self.fleet, "--id", str(agent_id),
            "--agent-port-base", str(self.agent_base), "--plant-port-base", str(self.plant_base),
            "--vehicle-timeout", "60", *self.agent_args, *self.zenoh.to_argv(),
        ]

    def start_agent(self, agent_id: int, *, name: str | None = None) -> Any:
        proc = self.procs.start(name or f"agent{agent_id}", self.agent_argv(agent_id))
        self.agents[agent_id] = proc
        return proc

    def start_agents(self, ids: Iterable[int] | None = None) -> None:
        for i in ids or self.ids:
            self.start_agent(i)

    def kill(self, agent_id: int) -> int:
        """SIGKILL an agent's process group; returns the wall-clock ns just before the kill."""
        proc = self.agents[agent_id]
        kill_ns = time.time_ns()
        proc.signal(signal.SIGKILL)
        proc.wait(10)
        return kill_ns

    def restart(self, agent_id: int) -> Any:
        return self.start_agent(agent_id, name=f"agent{agent_id}_restart_{uuid.uuid4().hex[:4]}")

    # --- ground side ---------------------------------------------------------------------------

    def status(self, agent_id: int) -> AgentStatus | None:
        with self._lock:
            return self._statuses.get(agent_id)

    def status_log(self) -> list[AgentStatus]:
        with self._lock:
            return list(self._status_log)

    def wait_state(self, *states: str, ids: Iterable[int] | None = None, timeout_s: float = 60.0) -> None:
        ids = list(ids or self.ids)

        def done() -> bool:
            self._check_children()
            return all((st := self.status(i)) is not None and st.state in states for i in ids)

        try:
            wait_for(done, timeout_s, f"agents {ids} in state {'/'.join(states)}", poll_s=0.05)
        except AssertionError:
            now = {i: (st.state, st.last_error) if (st := self.status(i)) else None for i in ids}
            raise AssertionError(f"agents not {states} after {timeout_s} s: {now}") from None

    def _check_children(self) -> None:
        for i, proc in self.agents.items():
            if proc.poll() is not None and proc.returncode not in (0, -9):
                raise AssertionError(f"agent {i} exited with {proc.returncode}")

    def upload(self, ids: Iterable[int] | None = None, timeout_s: float = 5.0) -> dict[int, ConfigAck]:
        acks = {}
        for i in ids or self.ids:
            ack = transport.upload_config(self.session, self.fleet, self.configs[i], timeout_s=timeout_s)
            assert ack.ok, f"agent {i} refused its configuration: {ack.reason}"
            acks[i] = ack
        return acks

    def command(
        self, kind: str, ids: Iterable[int] | None = None, t0_ns: int | None = None, timeout_s: float = 5.0
    ) -> dict[int, CommandAck]:
        ids = list(ids or self.ids)
        cmd = FleetCommand(
            cmd_id=uuid.uuid4().hex, kind=kind, issued_ns=time.time_ns(), t0_ns=t0_ns,  # type: ignore[arg-type]
            targets=ids,
        )
        acks = transport.send_command(self.session, self.fleet, cmd, ids, timeout_s=timeout_s, retries=4)
        missing = sorted(set(ids) - set(acks))
        assert not missing, f"no {kind} ack from agents {missing}"
        return acks

    def takeoff(self, ids: Iterable[int] | None = None, timeout_s: float = 60.0) -> None:
        ids = list(ids or self.ids)
        acks = self.command("takeoff", ids)
        refused = {i: a.reason for i, a in acks.items() if not a.ok}
        assert not refused, f"takeoff refused: {refused}"
        self.wait_state("ready", ids=ids, timeout_s=timeout_s)

    def start(self, t0_ns: int | None = None, ids: Iterable[int] | None = None, lead_s: float = 0.5) -> int:
        ids = list(ids or self.ids)
        t0 = t0_ns if t0_ns is not None else time.time_ns() + int(lead_s * 1e9)
        acks = self.command("start", ids, t0_ns=t0)
        refused = {i: a.reason for i, a in acks.items() if not a.ok}
        assert not refused, f"start refused: {refused}"
        if self.t0_ns is None:
            self.t0_ns = t0
        return t0

    def mission_time_s(self) -> float:
        assert self.t0_ns is not None
        return (time.time_ns() - self.t0_ns) / 1e9

    def wait_mission_time(self, t_s: float) -> None:
        while self.mission_time_s() < t_s:
            self._check_children()
            time.sleep(min(0.2, max(t_s - self.mission_time_s(), 0.0) + 0.01))

    # --- recordings ------------------------------------------------------------------------------

    def truth(self) -> list[TruthFrame]:
        raw = list(self._truth)
        return [decode(b, TruthFrame) for b in raw]

    def controls(self, agent_id: int | None = None) -> list[ControlReport]:
        raw = list(self._controls)
        out = [decode(b, ControlReport) for b in raw]
        return [r for r in out if agent_id is None or r.agent_id == agent_id]

    def states(self) -> list[AgentState]:
        """Every AgentState received (undecodable ones, e.g. a test's garbage, are skipped)."""
        out = []
        for b in list(self._states):
            try:
                out.append(decode(b, AgentState))
            except WireError:
                continue
        return out

    def edges(self) -> list[tuple[int, int, int, float]]:
        return edge_list(self.configs)

    def scaling(self) -> ScalingSpec:
        return next(iter(self.configs.values())).scaling


def stall_intervals(
    frames: list[TruthFrame],
    reports: list[ControlReport],
    t0_ns: int,
    gap_s: float = report.STALL_GAP_S,
    settle_s: float = report.STALL_SETTLE_S,
) -> list[tuple[float, float, float]]:
    """(start, end, gap) in mission seconds after each stall of the machine.

    swarm.recording.report.stall_intervals over the truth stamps (the plant did not run) and each
    agent's tick stamps (its vehicle flew its last command meanwhile): a gap of more than
    gap_s (three 50 Hz periods) starts an interval that lasts until settle_s after it.
    """
    by_agent: dict[int, list[int]] = {}
    for r in reports:
        by_agent.setdefault(r.agent_id, []).append(r.stamp_ns)
    series = [[f.stamp_ns for f in frames], *by_agent.values()]
    return report.stall_intervals(series, t0_ns, gap_s, settle_s)


@dataclass(frozen=True)
class FormationMetrics:
    t_s: np.ndarray  # mission time of each truth frame in the window
    max_abs_error_m: np.ndarray  # per frame, over every edge
    steady_state_max_abs_error_m: float  # over the frames outside `exclude` (all by default)
    raw_steady_state_max_abs_error_m: float  # over every frame of the window
    stall_excluded_fraction: float  # of the window's frames left out by `exclude`
    plant_stalls: int  # gaps of more than 3 telemetry periods between truth frames (diagnostic)
    angular_velocity_rad_s: float  # mean turn rate of the formation's heading over the window
    side_m: np.ndarray  # |p1 - p2| per frame
    centroid_ne_m: np.ndarray  # per frame
    heading_rad: np.ndarray  # unwrapped heading of the formation (from edge 1)
    longest_stall_s: float = 0.0  # of the `reports` stalls overlapping the window
    machine_stalls: int = 0  # how many of those there are
    freeze_allowance_m: float = 0.0  # the error a freeze that long explains (swarm.recording.report)
    kept: np.ndarray | None = None  # per frame: outside `exclude` and the machine's stalls

    @property
    def side_kept_m(self) -> np.ndarray:
        """|p1 - p2| over the frames outside the machine's stalls (all if none were left out)."""
        return self.side_m if self.kept is None or not self.kept.any() else self.side_m[self.kept]


def formation_metrics(
    frames: list[TruthFrame],
    edges: list[tuple[int, int, int, float]],
    spec: ScalingSpec,
    t0_ns: int,
    window_s: tuple[float, float],
    dims: int = 2,
    exclude: Iterable[tuple[float, ...]] = (),
    reports: list[ControlReport] | None = None,
    settle_s: float = report.STALL_SETTLE_S,
) -> FormationMetrics:
    """Formation error and motion from the plant's truth (world NED), over a mission-time window.

    e_k = ||p_tail - p_head|| - (1 + s(t)) d_k*; the heading is the direction of the first
    edge's vector in the north-east plane (positive from north toward east, the scenario's
    axis 1 toward axis 2), unwrapped; its mean rate is the angular velocity. plant_stalls
    counts the moments the plant did not run for 3 periods (a busy machine: the explanation
    when an error spike shows up). `exclude` (e.g. stall_intervals) leaves frames out of
    steady_state_max_abs_error_m only. With `reports` (the agents' control reports), the
    machine's stalls (stall_intervals, each for settle_s after it) are left out too, and
    freeze_allowance_m says how much
    error the longest one explains (the raw maximum should stay under 0.05 m plus that).
    """
    stalls = stall_intervals(frames, reports, t0_ns, settle_s=settle_s) if reports is not None else []
    mission_s = fleet_mission_clock(reports or [], t0_ns)  # d(t) stands in a fleet pause
    stalls = [st for st in stalls if st[1] >= window_s[0] and st[0] <= window_s[1]]
    exclude = [*exclude, *stalls]
    longest = max((g for _a, _b, g in stalls), default=0.0)
    lo, hi = window_s
    rows = []
    for fr in frames:
        t = (fr.stamp_ns - t0_ns) / 1e9
        if lo <= t <= hi:
            pos = {v.id: np.asarray(v.position[:dims] if dims == 3 else v.position[:2]) for v in fr.vehicles}
            rows.append((t, pos, mission_s(fr.stamp_ns)))
    assert len(rows) > 10, f"only {len(rows)} truth frames in the window {window_s}"
    rows.sort(key=lambda r: r[0])
    t_s = np.array([r[0] for r in rows])
    errs = []
    sides = []
    heading = []
    centroid = []
    zs = []
    _k, t1, h1, _d1 = edges[0]
    for _t, pos, t_mission in rows:
        zs.append([pos[tail] - pos[head] for _k, tail, head, _d in edges])
        s = float(scaling.s_of_t(spec, t_mission))
        e = [np.linalg.norm(pos[tail] - pos[head]) - (1 + s) * d for _k, tail, head, d in edges]
        errs.append(np.max(np.abs(e)))
        z = pos[t1] - pos[h1]
        sides.append(np.linalg.norm(z))
        heading.append(np.arctan2(z[1], z[0]))
        centroid.append(np.mean([pos[i][:2] for i in pos], axis=0))
    heading_u = np.unwrap(np.array(heading))
    # The mean turn rate over the window (with constant mu_omega the rate varies as
    # w / (1 + s(t)): a fitted line would weight it unevenly).
    slope = float((heading_u[-1] - heading_u[0]) / (t_s[-1] - t_s[0]))
    errs_a = np.array(errs)
    keep = np.ones(t_s.size, dtype=bool)
    for a, b, *_gap in exclude:
        keep &= ~((t_s >= a) & (t_s <= b))
    return FormationMetrics(
        t_s=t_s,
        max_abs_error_m=errs_a,
        steady_state_max_abs_error_m=float(errs_a[keep].max()) if keep.any() else math.inf,
        raw_steady_state_max_abs_error_m=float(errs_a.max()),
        stall_excluded_fraction=float(1.0 - keep.mean()),
        plant_stalls=int(np.sum(np.diff(t_s) > 0.06)),
        angular_velocity_rad_s=slope,
        side_m=np.array(sides),
        centroid_ne_m=np.array(centroid),
        heading_rad=heading_u,
        longest_stall_s=longest,
        machine_stalls=len(stalls),
        freeze_allowance_m=report.freeze_allowance_m(t_s, np.array(zs), longest),
        kept=keep,
    )


def fleet_mission_clock(reports: Iterable[ControlReport], t0_ns: int) -> Callable[[int], float]:
    """stamp (ns) -> the fleet's mission time (s), which stands through each fleet pause: from
    the latest control report at or before the stamp (its mission_t0_ns, t0 plus the pauses
    so far); (stamp - t0) before any, or for reports that do not carry it."""
    pairs = sorted((r.stamp_ns, r.mission_t0_ns) for r in reports if r.mission_t0_ns is not None)
    stamps = np.array([p[0] for p in pairs], dtype=np.int64)
    epochs = [p[1] for p in pairs]

    def mission_s(stamp_ns: int) -> float:
        i = int(np.searchsorted(stamps, stamp_ns, side="right")) - 1
        return (stamp_ns - (epochs[i] if i >= 0 else t0_ns)) / 1e9

    return mission_s


def max_edge_errors(
    frames: list[TruthFrame],
    edges: list[tuple[int, int, int, float]],
    spec: ScalingSpec,
    t0_ns: int,
    dims: int = 2,
    reports: Iterable[ControlReport] = (),
) -> tuple[np.ndarray, np.ndarray]:
    """(time since t0, max over edges of |e_k|) of every truth frame, sorted by time; d(t) on the
    fleet's mission clock when the agents' control reports are given (fleet_mission_clock)."""
    mission_s = fleet_mission_clock(reports, t0_ns)
    rows = []
    for fr in frames:
        t = (fr.stamp_ns - t0_ns) / 1e9
        pos = {v.id: np.asarray(v.position[:dims]) for v in fr.vehicles}
        s = float(scaling.s_of_t(spec, mission_s(fr.stamp_ns)))
        e = [np.linalg.norm(pos[tail] - pos[head]) - (1 + s) * d for _k, tail, head, d in edges]
        rows.append((t, float(np.max(np.abs(e)))))
    rows.sort()
    arr = np.array(rows) if rows else np.zeros((0, 2))
    return arr[:, 0], arr[:, 1]


STRICT = os.environ.get("SWARM_STRICT") == "1"  # `make acceptance`: the raw maximum too
