"""Process faults on one live fleet: agents killed and hung, the recorder and the ground station
killed, each produced for real (SIGKILL / SIGSTOP on the process group) and judged on the
plant's truth, the agents' control reports and statuses, the ground station's output and the
recording.

One module-scoped fleet flies one long mission of the paper's square: recorder + SITL plant +
4 agents (tests/harness.py) + `swarm-ground run --duration 300` as a subprocess, which owns the
mission (upload, takeoff, start, rejoin). The tests run in file order and each begins from a
reconverged formation:

  clean baseline -> agent 2 SIGKILL, restart, rejoin -> agent 3 SIGSTOP past its lease,
  SIGCONT -> agent 4 SIGSTOP for 0.75 s (past the offboard-loss timer, inside the lease: its
  vehicle fails safe to HOLD, the agent goes to "error" and back into the mission) ->
  recorder SIGKILL, `swarm recover`, restart -> ground station SIGKILL, fleet flies on ->
  agent 2 SIGSTOP for 0.75 s with no ground station at all (the agent recovers by itself) ->
  a new ground station monitors, holds and stops the fleet -> every survivor exits 0 on
  SIGTERM.

An agent that a machine stall (not a test) leaves in "error" goes back into the mission by
itself (agent_proc.agent) or through the run's ground station (Rejoiner); before each test
FaultFleet.heal waits for that (printed as self_recovered_agents) and only puts an agent
still in error after SELF_HEAL_S back by hand (printed as healed_agents), so that one failure
does not fail every later test.

Numbers (hold latencies, detection and reconvergence times) are printed; bench/bench_faults.py
measures the same things and writes bench/results/faults.json. Thresholds are behaviour (the
offboard-loss timer is 0.5 s, the neighbour timeout 0.5 s, the agents' Zenoh lease 1 s), given
the slack a loaded 2-core box needs; formation errors come from the truth, which no agent sees.
"""

from __future__ import annotations

import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from harness import (
    FleetHarness,
    FormationMetrics,
    design_angular_velocity,
    formation_metrics,
    max_edge_errors,
)
from support import PY, REPO, Child, Procs, new_fleet, wait_for

from swarm.errors import WireError
from swarm.formation import scaling
from swarm.messages import AgentConfig, AgentStatus, ControlReport, TruthFrame, decode
from swarm.net import keys, transport

__all__ = [
    "NS",
    "SCENARIO",
    "CLEAN_TOL_M",
    "RECONVERGED_TOL_M",
    "STILL_M_S",
    "Tap",
    "edge_errors",
    "reconverged_ns",
    "still_since_ns",
    "first_hold",
    "window_metrics",
    "window_quantile_m",
    "describe",
    "expected_turn_rate",
    "wait_reconverged",
    "plant_status",
    "heal_agents",
    "back_in_mission_ns",
]

pytestmark = pytest.mark.slow

NS = 1_000_000_000
SCENARIO = REPO / "scenarios" / "paper_square.toml"
# Steady-state max |e| of a clean distributed run of the paper's square (test_agent, test_launcher).
CLEAN_TOL_M = 0.05
# "Reconverged" (the issue): max |e| below this, and staying there for RECONVERGED_HOLD_S.
RECONVERGED_TOL_M = 0.1
RECONVERGED_HOLD_S = 1.0
STILL_M_S = 0.05  # horizontal speed under which a vehicle counts as holding
STALL_SETTLE_S = 0.5
# A stall this long ages states most of the way to the 0.5 s neighbour timeout: agents may hold
# on stale states (as they must), and a window holding it measures the machine, not a fault.
MACHINE_FREEZE_S = 0.3
BACK_SETTLE_S = 3.0  # > the agent's MODE_GRACE_S (2.5 s) for a vehicle that left OFFBOARD
SELF_HEAL_S = 15.0  # an agent in error must be back by itself within this (it retries every 3 s)
# Windows are judged on the 90th percentile of the per-frame max |e|, not on the maximum: on a
# shared, loaded 2-core box the maximum is set by scheduler stalls (every process of the run
# descheduled for 60-200 ms, several times a second at load 10), which no fault here causes.
# Clean windows measure p90 ~0.01-0.02 m; the maximum and the maximum outside stalls are printed.
WINDOW_QUANTILE = 90
# The mission outlasts the whole module; the ground station is killed before it ends.
MISSION_S = 300
# Paper square edges (tail, head): 1-2, 2-3, 3-1, 4-3, 4-1.
NEIGHBOURS = {1: (2, 3, 4), 2: (1, 3), 3: (1, 2, 4), 4: (1, 3)}

NUMBERS: dict[str, float] = {}  # everything measured here, printed by the last test


# --- shared tools (also used by test_fault_injection.py and test_live_garbage.py) -----------


class Tap:
    """Truth frames and control reports of a fleet, decoded incrementally.

    Undecodable payloads (a test's garbage on the same keys) are skipped and counted, unlike
    FleetHarness.truth()/controls(), which raise on them.
    """

    def __init__(self, session: Any, fleet: str) -> None:
        self._raw: dict[type, list[bytes]] = {TruthFrame: [], ControlReport: []}
        self._out: dict[type, list[Any]] = {TruthFrame: [], ControlReport: []}
        self._cursor = {TruthFrame: 0, ControlReport: 0}
        self._lock = threading.Lock()
        self.undecodable = 0
        truth_raw, control_raw = self._raw[TruthFrame], self._raw[ControlReport]
        # Callbacks only append bytes (never decode in the Zenoh runtime).
        self._subs = [
            session.declare_subscriber(
                keys.plant_truth(fleet), lambda s: truth_raw.append(s.payload.to_bytes())
            ),
            session.declare_subscriber(
                keys.all_agent_controls(fleet), lambda s: control_raw.append(s.payload.to_bytes())
            ),
        ]

    def _drain(self, kind: type) -> list[Any]:
        with self._lock:
            raw, out = self._raw[kind], self._out[kind]
            end = len(raw)
            for payload in raw[self._cursor[kind]:end]:
                try:
                    out.append(decode(payload, kind))
                except WireError:
                    self.undecodable += 1
            self._cursor[kind] = end
            return list(out)

    def truth(self, since_ns: int = 0) -> list[TruthFrame]:
        frames = self._drain(TruthFrame)
        return [f for f in frames if f.stamp_ns >= since_ns] if since_ns else frames

    def controls(self, agent_id: int | None = None, since_ns: int = 0) -> list[ControlReport]:
        return [
            r for r in self._drain(ControlReport)
            if r.stamp_ns >= since_ns and (agent_id is None or r.agent_id == agent_id)
        ]

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # the session may already be closed
                pass


def edge_errors(
    frames: list[TruthFrame], configs: dict[int, AgentConfig], t0_ns: int,
    reports: list[ControlReport] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(stamp ns, max over edges of |e_k|) per truth frame, sorted by time; d(t) on the fleet's
    mission clock (it stands in a fleet pause) when the control reports are given."""
    from harness import edge_list

    spec = next(iter(configs.values())).scaling
    t_s, err = max_edge_errors(frames, edge_list(configs), spec, t0_ns, reports=reports or ())
    return t0_ns + np.round(t_s * NS).astype(np.int64), err


def reconverged_ns(
    frames: list[TruthFrame],
    configs: dict[int, AgentConfig],
    t0_ns: int,
    since_ns: int,
    tol_m: float = RECONVERGED_TOL_M,
    hold_s: float = RECONVERGED_HOLD_S,
    reports: list[ControlReport] | None = None,
) -> int | None:
    """The first instant after since_ns from which max |e| < tol_m has held for hold_s."""
    stamps, err = edge_errors([f for f in frames if f.stamp_ns >= since_ns], configs, t0_ns, reports)
    if stamps.size == 0:
        return None
    bad = np.flatnonzero(err >= tol_m)
    first_good = int(bad[-1]) + 1 if bad.size else 0
    if first_good >= stamps.size or stamps[-1] - stamps[first_good] < hold_s * NS:
        return None
    return int(stamps[first_good])


def wait_reconverged(
    tap: Tap, configs: dict[int, AgentConfig], t0_ns: int, since_ns: int, timeout_s: float,
    what: str, tol_m: float = RECONVERGED_TOL_M,
) -> int:
    """Block until the formation has reconverged after since_ns; returns that instant (ns)."""
    found = wait_for(
        lambda: reconverged_ns(tap.truth(since_ns), configs, t0_ns, since_ns, tol_m,
                               reports=tap.controls(since_ns=since_ns - NS)),
        timeout_s, what, poll_s=0.25,
    )
    return int(found)  # type: ignore[arg-type]


def _horizontal_speed(frame: TruthFrame, vehicle: int) -> float:
    v = next(x for x in frame.vehicles if x.id == vehicle)
    return float(np.hypot(v.velocity[0], v.velocity[1]))


def still_since_ns(
    frames: list[TruthFrame], vehicle: int, since_ns: int, until_ns: int, limit_m_s: float = STILL_M_S
) -> int | None:
    """The first frame in [since, until] from which the vehicle stayed under limit_m_s
    (horizontally) up to until_ns; None if it was still moving at the end."""
    sel = sorted((f for f in frames if since_ns <= f.stamp_ns <= until_ns), key=lambda f: f.stamp_ns)
    if not sel:
        return None
    moving = [k for k, f in enumerate(sel) if _horizontal_speed(f, vehicle) >= limit_m_s]
    first = moving[-1] + 1 if moving else 0
    return sel[first].stamp_ns if first < len(sel) else None


def max_speed(frames: list[TruthFrame], vehicles: list[int], since_ns: int, until_ns: int) -> float:
    sel = [f for f in frames if since_ns <= f.stamp_ns <= until_ns]
    assert sel, f"no truth frames in [{since_ns}, {until_ns}]"
    return max(_horizontal_speed(f, v) for f in sel for v in vehicles)


def first_hold(reports: list[ControlReport], agent: int, culprit: int, since_ns: int) -> ControlReport | None:
    """The first report of `agent` after since_ns holding because `culprit` is stale or gone."""
    for r in sorted(reports, key=lambda r: r.stamp_ns):
        if r.agent_id == agent and r.stamp_ns >= since_ns and r.holding and culprit in r.stale_neighbours:
            return r
    return None


def window_metrics(
    tap: Tap, configs: dict[int, AgentConfig], t0_ns: int, start_ns: int, end_ns: int,
    ids: list[int] | None = None,
) -> FormationMetrics:
    """Formation metrics over [start, end] from the truth, machine stalls excluded from the
    steady-state maximum.

    A stall (harness.stall_intervals: > 60 ms without a truth frame or a tick of one of `ids`)
    excludes the STALL_SETTLE_S after it: with gain 5 a 0.1 s stall's error is gone in ~0.3 s.
    """
    from harness import edge_list

    frames = tap.truth(start_ns - NS)
    reports = [r for r in tap.controls(since_ns=start_ns - NS) if ids is None or r.agent_id in ids]
    spec = next(iter(configs.values())).scaling
    window = ((start_ns - t0_ns) / NS, (end_ns - t0_ns) / NS)
    return formation_metrics(frames, edge_list(configs), spec, t0_ns, window, reports=reports,
                             settle_s=STALL_SETTLE_S)


def window_quantile_m(m: FormationMetrics, q: float = WINDOW_QUANTILE) -> float:
    return float(np.percentile(m.max_abs_error_m, q))


def describe(m: FormationMetrics) -> str:
    quiet = m.steady_state_max_abs_error_m
    return (
        f"max |e| p50 {np.median(m.max_abs_error_m):.4f} p{WINDOW_QUANTILE}"
        f" {window_quantile_m(m):.4f} max {m.raw_steady_state_max_abs_error_m:.4f} m"
        f" (max outside stalls {quiet:.4f} m, {100 * m.stall_excluded_fraction:.0f}% of"
        f" {m.t_s.size} frames after stalls)"
    )


def expected_turn_rate(w_rad_s: float, cfg: AgentConfig, t_s: np.ndarray) -> float:
    """Mean turn rate over the window: w / (1 + s(t)) averaged (no scale compensation)."""
    if cfg.scale_compensated_rotation:
        return w_rad_s
    t = np.linspace(t_s[0], t_s[-1], 20001)
    return float(np.mean(w_rad_s / scaling.scale_of_t(cfg.scaling, t)))


def back_in_mission_ns(
    h: FleetHarness, agent: int, since_ns: int, t0_ns: int, settle_s: float = BACK_SETTLE_S
) -> int | None:
    """When the agent's final run of "running" statuses (mission t0_ns) since since_ns began,
    once its latest status is at least settle_s after since_ns; else None.

    A resumed process publishes "running" for a tick or two before it reads its vehicle's
    HOLD heartbeat and goes to "error": only a streak that lasts past the settle time counts.
    "holding" counts as running: back in the mission, an agent holds with the whole fleet
    until the fleet pause that its absence caused is over (swarm.formation.pause).
    """
    log = sorted((st for st in h.status_log() if st.agent_id == agent and st.stamp_ns > since_ns),
                 key=lambda st: st.stamp_ns)
    if not log or log[-1].stamp_ns < since_ns + settle_s * NS:
        return None
    first = None
    for st in log:
        ok = st.state in ("running", "holding") and st.mission_t0_ns == t0_ns
        first = (first or st.stamp_ns) if ok else None
    return first


def heal_agents(h: FleetHarness, t0_ns: int) -> list[int]:
    """Agents in "error" back into the mission by hand (takeoff, ready, start with t0)."""
    healed = []
    for i in h.ids:
        st = h.status(i)
        if st is None or st.state != "error":
            continue
        print(f"healing agent {i} ({st.last_error}): takeoff + start with the mission t0")
        h.command("takeoff", [i])
        h.wait_state("ready", "running", ids=[i], timeout_s=30)
        h.command("start", [i], t0_ns=t0_ns)
        healed.append(i)
    return healed


# --- the module's fleet ---------------------------------------------------------------------


@dataclass
class FaultFleet:
    h: FleetHarness
    procs: Procs
    root: Path
    tap: Tap
    agents_alive: transport.LivelinessWatcher
    ground: Child
    recorder: Child
    t0_ns: int
    config_id: int
    killed: set[int] = field(default_factory=set)  # pids SIGKILLed on purpose

    @property
    def configs(self) -> dict[int, AgentConfig]:
        return self.h.configs

    def ground_log(self) -> str:
        return self.procs.log("ground_run")

    def reconverged(self, since_ns: int, timeout_s: float, what: str) -> int:
        return wait_reconverged(self.tap, self.configs, self.t0_ns, since_ns, timeout_s, what)

    def require_converged(self) -> None:
        """Every agent running in the mission and the formation within the tolerance now."""
        self.heal()
        self.h.wait_state("running", timeout_s=30)
        now = time.time_ns()
        self.reconverged(now - int(0.5 * NS), 40, "the formation to be converged")

    def heal(self) -> None:
        """Agents a machine stall left in "error": wait for them to come back by themselves;
        put those still in error after SELF_HEAL_S back by hand (a defect: counted)."""
        stuck = [i for i in self.h.ids if (st := self.h.status(i)) is not None and st.state == "error"]
        if not stuck:
            return
        print(f"agents {stuck} in error: waiting up to {SELF_HEAL_S:g} s for them to come back")
        try:
            wait_for(lambda: all(self.h.status(i).state != "error" for i in stuck), SELF_HEAL_S,
                     "the agents in error to come back by themselves")
            NUMBERS["self_recovered_agents"] = NUMBERS.get("self_recovered_agents", 0) + len(stuck)
            return
        except AssertionError:
            pass
        healed = heal_agents(self.h, self.t0_ns)
        if healed:
            NUMBERS["healed_agents"] = NUMBERS.get("healed_agents", 0) + len(healed)

    def metrics_over(self, start_ns: int, end_ns: int, label: str) -> FormationMetrics:
        """Wait until the truth covers [start, end]; its metrics; the formation must be within
        the clean tolerance (WINDOW_QUANTILE)."""
        wait_for(lambda: self.tap.truth() and self.tap.truth()[-1].stamp_ns > end_ns,
                 (end_ns - time.time_ns()) / NS + 15, "truth up to the end of the window")
        m = window_metrics(self.tap, self.configs, self.t0_ns, start_ns, end_ns)
        print(f"{label}, {(end_ns - start_ns) / NS:.1f} s: {describe(m)}")
        assert window_quantile_m(m) < CLEAN_TOL_M, f"{label}: {describe(m)}"
        return m

    def ground_cli(self, *args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
        argv = [PY, "-m", "ground_station", *args, "--fleet", self.h.fleet]
        return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def ff(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultFleet]:
    root = tmp_path_factory.mktemp("faults")
    procs = Procs(root)
    began = time.monotonic()
    try:
        with FleetHarness(procs, scenario=SCENARIO, fleet=new_fleet("flt")) as h:
            tap = Tap(h.session, h.fleet)
            watcher = transport.LivelinessWatcher(h.session, h.fleet, "agent")
            try:
                recorder = procs.start("recorder", _recorder_argv(h.fleet, root))
                h.start_plant()
                h.start_agents()
                h.wait_state("waiting_config", timeout_s=60)
                wait_for(lambda: "recording " in procs.log("recorder"), 30, "the recorder to start")
                ground = procs.start(
                    "ground_run",
                    [PY, "-m", "ground_station", "run", str(SCENARIO), "--fleet", h.fleet,
                     "--duration", str(MISSION_S)],
                )
                h.wait_state("running", timeout_s=90)
                t0 = h.status(1).mission_t0_ns
                assert t0 is not None and all(h.status(i).mission_t0_ns == t0 for i in h.ids)
                h.t0_ns = t0
                fleet = FaultFleet(h, procs, root, tap, watcher, ground, recorder, t0,
                                   h.status(1).config_id)
                NUMBERS["fleet_start_to_mission_s"] = time.monotonic() - began
                yield fleet
            finally:
                tap.close()
                watcher.close()
    finally:
        procs.close()


def _recorder_argv(fleet: str, root: Path) -> list[str]:
    return [PY, "-m", "swarm", "record", "--fleet", fleet, "--out", str(root / "run.mcap"),
            "--scenario", str(SCENARIO)]


def _report(key: str, value: float, unit: str = "s") -> None:
    NUMBERS[key] = value
    print(f"{key}: {value:.3f} {unit}")


# --- the tests, in mission order -------------------------------------------------------------


def test_clean_mission_converges(ff: FaultFleet) -> None:
    start = ff.reconverged(ff.t0_ns, 60, "the formation to converge")
    _report("convergence_after_t0_s", (start - ff.t0_ns) / NS)
    m = ff.metrics_over(start + NS, start + 5 * NS, "clean")
    _report("clean_p90_max_abs_error_m", window_quantile_m(m), "m")
    _report("clean_max_abs_error_m", m.raw_steady_state_max_abs_error_m, "m")
    assert re.search(r"agents: 4 running \| max \|e\|", ff.ground_log())


def test_agent_sigkill_holds_then_rejoins_the_mission(ff: FaultFleet) -> None:
    ff.require_converged()
    h, tap = ff.h, ff.tap
    log_mark = len(ff.ground_log())
    plant_mark = len(ff.procs.log("plant"))
    port = h.agent_base + 2 - 1  # where vehicle 2 sends its telemetry: free once agent 2 is dead
    ff.killed.add(h.agents[2].pid)
    kill_ns = h.kill(2)

    # The plant's failsafe, seen over MAVLink as the autopilot announces it: HOLD.
    hold_heartbeat_ns, mode = _wait_hold_heartbeat(port, vehicle=2, timeout_s=5.0)
    _report("sigkill_vehicle_hold_heartbeat_s", (hold_heartbeat_ns - kill_ns) / NS)
    assert mode == "AUTO.LOITER"
    wait_for(lambda: "vehicle 2: offboard setpoints lost: HOLD (failsafe)"
             in ff.procs.log("plant")[plant_mark:], 5, "the plant's failsafe log line")

    # The ground station shows it lost (event + the per-second summary line).
    wait_for(lambda: "event: agent 2 lost (liveliness)" in ff.ground_log()[log_mark:], 10,
             "the ground station to report agent 2 lost")
    wait_for(lambda: re.search(r"agents: [^|]*1 lost", ff.ground_log()[log_mark:]), 10,
             "a monitor line with agent 2 lost")
    wait_for(lambda: time.time_ns() > kill_ns + int(1.2 * NS), 5, "1.2 s after the kill")
    restart_ns = time.time_ns()

    # Vehicle 2 stopped by the setpoint timeout; its neighbours 1 and 3 hold on liveliness.
    frames = tap.truth(kill_ns - NS)
    still = still_since_ns(frames, 2, kill_ns, restart_ns)
    assert still is not None, "vehicle 2 kept moving after its agent died"
    _report("sigkill_vehicle_still_s", (still - kill_ns) / NS)
    assert still - kill_ns < 0.8 * NS
    reports = tap.controls(since_ns=kill_ns)
    for nb in (1, 3):
        first = first_hold(reports, nb, 2, kill_ns)
        assert first is not None, f"agent {nb} never held for its dead neighbour 2"
        _report(f"sigkill_neighbour{nb}_hold_s", (first.stamp_ns - kill_ns) / NS)
        assert first.stamp_ns - kill_ns < 0.5 * NS
        assert "neighbour 2 not alive" in first.hold_reason
        # The fleet pause first coasts with vehicle 2 until its failsafe (its last state + 0.5 s,
        # before the kill + 0.5 s), then holds: still from then on.
        coast_end_ns = max((r.stamp_ns for r in reports if r.agent_id == nb and r.coast_body_m_s is not None),
                           default=first.stamp_ns)
        _report(f"sigkill_neighbour{nb}_coast_s", (coast_end_ns - kill_ns) / NS)
        assert coast_end_ns - kill_ns <= 0.55 * NS  # (kill_ns: the test's clock, before the signal)
        assert max_speed(frames, [nb], coast_end_ns + NS // 10, restart_ns) < STILL_M_S
    # Agent 4 does not neighbour 2: it never counts 2 as stale (the law is local).
    assert all(2 not in r.stale_neighbours for r in reports if r.agent_id == 4)
    print(f"ground station after the kill:\n{ff.ground_log()[log_mark:][-600:]}")

    # Restarted with the same id: the run's ground station reconfigures it, same t0.
    h.restart(2)

    def rejoined() -> bool:
        st = h.status(2)
        return (st is not None and st.stamp_ns > restart_ns and st.state == "running"
                and st.mission_t0_ns == ff.t0_ns and st.config_id == ff.config_id)

    wait_for(rejoined, 60, "agent 2 to rejoin the mission with the same t0")
    _report("sigkill_restart_to_running_s", (h.status(2).stamp_ns - restart_ns) / NS)
    wait_for(lambda: "agent 2 rejoined the mission (same t0)" in ff.ground_log()[log_mark:], 10,
             "the ground station's rejoin event")
    back = ff.reconverged(restart_ns, 60, "the formation to reconverge after the restart")
    _report("sigkill_restart_to_reconverged_s", (back - restart_ns) / NS)
    h.wait_state("running", timeout_s=10)


def _wait_hold_heartbeat(port: int, vehicle: int, timeout_s: float) -> tuple[int, str]:
    """Listen on a dead agent's MAVLink port until the vehicle's HEARTBEAT says HOLD."""
    from swarm.mavlink.link import mavlink as _mavlink  # noqa: I001, F401  (sets MAVLINK20 first)
    from swarm.mavlink.px4 import HOLD as PX4_HOLD
    from swarm.mavlink.px4 import mode_name as px4_mode_name
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is not None and msg.get_srcSystem() == vehicle and msg.custom_mode == PX4_HOLD:
                return time.time_ns(), px4_mode_name(msg.custom_mode)
    finally:
        conn.close()
    raise AssertionError(f"vehicle {vehicle} announced no HOLD on port {port} within {timeout_s} s")


def test_agent_sigstop_detected_by_lease_then_sigcont_rejoins(ff: FaultFleet) -> None:
    ff.require_converged()
    h, tap = ff.h, ff.tap
    log_mark = len(ff.ground_log())
    ff.agents_alive.events()  # forget older joins and leaves
    proc = h.agents[3]
    hang_ns = time.time_ns()
    proc.signal(signal.SIGSTOP)
    try:
        gone = wait_for(
            lambda: next((ns for ident, alive, ns in ff.agents_alive.events()
                          if ident == "3" and not alive), None),
            10, "the agents' lease to expire on the hung agent 3",
        )
        _report("sigstop_lease_detection_s", (int(gone) - hang_ns) / NS)  # type: ignore[arg-type]
        assert int(gone) - hang_ns < 3 * NS  # type: ignore[arg-type]
        wait_for(lambda: "event: agent 3 lost (liveliness)" in ff.ground_log()[log_mark:], 10,
                 "the ground station to report agent 3 lost")
        wait_for(lambda: time.time_ns() > int(gone) + NS // 2, 5, "0.5 s past the detection")  # type: ignore[arg-type]
        cont_window_ns = time.time_ns()
        frames = tap.truth(hang_ns - NS)
        still = still_since_ns(frames, 3, hang_ns, cont_window_ns)
        assert still is not None, "vehicle 3 kept moving while its agent hung"
        _report("sigstop_vehicle_still_s", (still - hang_ns) / NS)
        assert still - hang_ns < 0.8 * NS
        reports = tap.controls(since_ns=hang_ns)
        for nb in NEIGHBOURS[3]:
            first = first_hold(reports, nb, 3, hang_ns)
            assert first is not None, f"agent {nb} never held for its hung neighbour 3"
            _report(f"sigstop_neighbour{nb}_hold_s", (first.stamp_ns - hang_ns) / NS)
            # A hung peer's last state ages out first (0.5 s), its lease later (1 s).
            assert first.stamp_ns - hang_ns < 1.0 * NS
            assert any("neighbour 3 not alive" in r.hold_reason for r in reports
                       if r.agent_id == nb and r.stamp_ns > int(gone)), (  # type: ignore[arg-type]
                f"agent {nb} never saw the lease of agent 3 expire")
    finally:
        cont_ns = time.time_ns()  # before the signal (see the failsafe test)
        proc.signal(signal.SIGCONT)

    def back() -> int | None:
        return back_in_mission_ns(h, 3, cont_ns, ff.t0_ns) if "3" in ff.agents_alive.alive() else None

    try:
        running_ns = int(wait_for(back, 30, "agent 3 back in the mission after SIGCONT"))  # type: ignore[arg-type]
    except AssertionError:
        st = h.status(3)
        raise AssertionError(
            f"agent 3 not back in the mission after SIGCONT: {st.state if st else '?'}"
            f" ({st.last_error if st else ''}); ground station:"
            f" {re.findall(r'event: .*agent 3.*', ff.ground_log()[log_mark:])}"
        ) from None
    _report("sigcont_to_running_s", (running_ns - cont_ns) / NS)
    print(f"ground station on agent 3: {re.findall(r'event: .*agent 3.*', ff.ground_log()[log_mark:])}")
    path = [s.state for s in h.status_log() if s.agent_id == 3 and s.stamp_ns > cont_ns]
    print(f"agent 3 after SIGCONT: {[k for k, _ in _runs(path)]}")
    back_ns = ff.reconverged(cont_ns, 60, "the formation to reconverge after SIGCONT")
    _report("sigcont_to_reconverged_s", (back_ns - cont_ns) / NS)
    assert proc.poll() is None


SHORT_HANG_S = 0.75  # past the 0.5 s offboard-loss timer, well inside the agents' 1 s lease


def test_agent_hung_shorter_than_its_lease_comes_back(ff: FaultFleet) -> None:
    ff.require_converged()
    h = ff.h
    proc = h.agents[4]
    plant_mark = len(ff.procs.log("plant"))
    log_mark = len(ff.ground_log())
    ff.agents_alive.events()
    hang_ns = time.time_ns()
    proc.signal(signal.SIGSTOP)
    try:
        wait_for(lambda: "vehicle 4: offboard setpoints lost" in ff.procs.log("plant")[plant_mark:],
                 5, "the failsafe of vehicle 4")
        wait_for(lambda: time.time_ns() >= hang_ns + int(SHORT_HANG_S * NS), 5, "the short hang")
    finally:
        cont_ns = time.time_ns()  # before the signal (see the failsafe test)
        proc.signal(signal.SIGCONT)
    lease_lapsed = any(ident == "4" and not alive for ident, alive, _ns in ff.agents_alive.events())
    if lease_lapsed:  # the box stalled this process past the lease: a long hang (recovers too)
        print("note: the lease of agent 4 lapsed during the hang (machine stall)")
    _report("short_hang_s", (cont_ns - hang_ns) / NS)

    try:
        running_ns = int(wait_for(lambda: back_in_mission_ns(h, 4, cont_ns, ff.t0_ns), 15,  # type: ignore[arg-type]
                                  "agent 4 back in the mission after a short hang"))
    except AssertionError:
        st = h.status(4)
        path = [k for k, _ in _runs([x.state for x in h.status_log() if x.agent_id == 4
                                     and x.stamp_ns > cont_ns])]
        raise AssertionError(
            f"agent 4 stays {st.state if st else '?'} ({st.last_error if st else ''}) after a"
            f" {(cont_ns - hang_ns) / NS:.2f} s hang; states since SIGCONT {path}"
        ) from None
    log = [st for st in h.status_log() if st.agent_id == 4 and st.stamp_ns > cont_ns]
    path = [k for k, _ in _runs([st.state for st in log])]
    print(f"agent 4 after SIGCONT: {path}; ground station:"
          f" {re.findall(r'event: .*agent 4.*', ff.ground_log()[log_mark:])}")
    assert "error" in path, path  # its vehicle had failed safe: it noticed
    _report("short_hang_cont_to_running_s", (running_ns - cont_ns) / NS)
    back = ff.reconverged(cont_ns, 60, "the formation to reconverge after the short hang")
    _report("short_hang_cont_to_reconverged_s", (back - cont_ns) / NS)


def _runs(items: list[str]) -> list[tuple[str, int]]:
    out: list[tuple[str, int]] = []
    for x in items:
        if out and out[-1][0] == x:
            out[-1] = (x, out[-1][1] + 1)
        else:
            out.append((x, 1))
    return out


def test_recorder_sigkill_recovered_and_restarted(ff: FaultFleet) -> None:
    from mcap.reader import make_reader

    from swarm.recording.mcap_io import iter_records

    ff.require_converged()
    h = ff.h
    mcap = ff.root / "run.mcap"
    ff.killed.add(ff.recorder.pid)
    kill_ns = time.time_ns()
    ff.recorder.signal(signal.SIGKILL)
    ff.recorder.wait(10)

    # The run goes on: every agent in the mission, the formation within the clean tolerance.
    ff.metrics_over(kill_ns, kill_ns + 3 * NS, "after the recorder's death")
    h.wait_state("running", timeout_s=5)

    # `swarm recover` salvages what was written; at most about a chunk (1 s) is lost.
    size_killed = mcap.stat().st_size
    # niced: a CPU burst of this test's own making must not starve the fleet
    done = subprocess.run(["nice", "-n", "10", PY, "-m", "swarm", "recover", str(mcap)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "input truncated" in done.stdout, done.stdout
    recovered = ff.root / "run.recovered.mcap"
    with open(recovered, "rb") as f:
        summary = make_reader(f).get_summary()  # the seeking reader needs a complete file
    assert summary is not None and summary.statistics is not None
    last_ns = summary.statistics.message_end_time
    _report("recorder_kill_lost_s", (kill_ns - last_ns) / NS)
    assert 0 <= kill_ns - last_ns < 1.5 * NS
    topics = {c.topic for c in summary.channels.values()}
    assert keys.plant_truth(h.fleet) in topics
    assert {keys.agent_state(h.fleet, i) for i in h.ids} <= topics
    truth = [r for r in iter_records(recovered, [keys.plant_truth(h.fleet)])]
    assert truth and decode(truth[-1].data, TruthFrame).t is not None
    print(done.stdout.strip())

    # A restarted recorder with the same --out writes a new file, never the old one.
    ff.recorder = ff.procs.start("recorder_restart", _recorder_argv(h.fleet, ff.root))
    wait_for(lambda: "recording " in ff.procs.log("recorder_restart"), 30,
             "the restarted recorder")
    assert f"-> {ff.root / 'run.1.mcap'}" in ff.procs.log("recorder_restart")
    wait_for(lambda: (ff.root / "run.1.mcap").exists()
             and (ff.root / "run.1.mcap").stat().st_size > 4096, 20,
             "the new recording to grow")
    assert mcap.stat().st_size == size_killed


def test_ground_station_sigkill_fleet_flies_on(ff: FaultFleet) -> None:
    ff.require_converged()
    h = ff.h
    ff.killed.add(ff.ground.pid)
    kill_ns = time.time_ns()
    ff.ground.signal(signal.SIGKILL)
    ff.ground.wait(10)

    # The agents never needed it: they keep flying the uploaded mission.
    m = ff.metrics_over(kill_ns + NS // 2, kill_ns + 5 * NS, "after the ground station's death")
    after = [s for s in h.status_log() if s.stamp_ns > kill_ns]
    # "holding" only if the box stalled a neighbour past the 0.5 s timeout; never stopped.
    assert after and {s.state for s in after} <= {"running", "holding"}, _runs([s.state for s in after])
    h.wait_state("running", timeout_s=5)
    want = expected_turn_rate(design_angular_velocity(SCENARIO), ff.configs[1], m.t_s)
    print(f"turn rate {m.angular_velocity_rad_s:.4f} rad/s (expected {want:.4f})")
    assert m.angular_velocity_rad_s == pytest.approx(want, rel=0.05)


def test_agent_failsafe_recovers_by_itself_without_a_ground_station(ff: FaultFleet) -> None:
    """Agent 2 SIGSTOPped for SHORT_HANG_S: its setpoints stop, vehicle 2 fails safe to HOLD
    (the plant, for real); no ground station is alive to help. The agent goes to "error",
    withholds its state (its neighbours 1 and 3 hold, naming 2 stale), re-enters OFFBOARD and
    the mission with the same t0 by itself, and the formation reconverges."""
    assert ff.ground.poll() is not None, "the run's ground station must be dead for this test"
    ff.require_converged()
    h, tap = ff.h, ff.tap
    proc = h.agents[2]
    name = proc.name
    plant_mark, agent_mark = len(ff.procs.log("plant")), len(ff.procs.log(name))
    hang_ns = time.time_ns()
    proc.signal(signal.SIGSTOP)
    try:
        wait_for(lambda: "vehicle 2: offboard setpoints lost" in ff.procs.log("plant")[plant_mark:],
                 5, "the failsafe of vehicle 2")
        failsafe_ns = time.time_ns()
        wait_for(lambda: time.time_ns() >= hang_ns + int(SHORT_HANG_S * NS), 5, "the short hang")
    finally:
        # Before the signal: a stopped agent stamps nothing, and once continued it may publish
        # before this process runs again (S15, 2026-12-22: reading MAVLink in its own loop, agent
        # 2 published "error" and went on to "arming" within 2 ms of the SIGCONT, stamped before
        # a cont_ns taken after it).
        cont_ns = time.time_ns()
        proc.signal(signal.SIGCONT)
    _report("selfheal_failsafe_seen_s", (failsafe_ns - hang_ns) / NS)

    def first(state: str, after_ns: int) -> AgentStatus | None:
        return next((st for st in sorted(h.status_log(), key=lambda st: st.stamp_ns)
                     if st.agent_id == 2 and st.stamp_ns > after_ns and st.state == state), None)

    error = wait_for(lambda: first("error", cont_ns), 5, "agent 2 to see its vehicle in HOLD")
    assert error is not None and "left OFFBOARD" in error.last_error, error
    assert error.mission_t0_ns == ff.t0_ns  # it remembers the mission
    running_ns = int(wait_for(lambda: back_in_mission_ns(h, 2, cont_ns, ff.t0_ns), 15,  # type: ignore[arg-type]
                              "agent 2 back in the mission by itself"))
    path = [k for k, _ in _runs([st.state for st in h.status_log()
                                 if st.agent_id == 2 and st.stamp_ns > cont_ns])]
    print(f"agent 2 after SIGCONT: {path}")
    assert path[:1] != ["stopped"] and "arming" in path, path
    _report("selfheal_cont_to_error_s", (error.stamp_ns - cont_ns) / NS)
    _report("selfheal_error_to_running_s", (running_ns - error.stamp_ns) / NS)
    assert (running_ns - error.stamp_ns) < 6 * NS
    assert "back into the mission" in ff.procs.log(name)[agent_mark:]

    # While it was in error and recovering it published no state; its neighbours held for it.
    withheld = [st for st in h.states() if st.agent_id == 2
                and error.stamp_ns + NS // 20 <= st.stamp_ns <= running_ns - NS // 20]
    assert not withheld, f"{len(withheld)} states of agent 2 while it did not control its vehicle"
    reports = tap.controls(since_ns=hang_ns)
    window = (error.stamp_ns + int(0.6 * NS), running_ns)
    for nb in NEIGHBOURS[2]:
        held = [r for r in reports if r.agent_id == nb and window[0] <= r.stamp_ns <= window[1]]
        assert held and all(r.holding and 2 in r.stale_neighbours for r in held), (
            nb, [(r.holding, r.hold_reason) for r in held][:5])
        resumed = next((r for r in reports if r.agent_id == nb and r.stamp_ns > running_ns
                        and not r.holding), None)
        assert resumed is not None, f"agent {nb} never resumed after agent 2 was back"
        _report(f"selfheal_neighbour{nb}_resumed_after_running_s", (resumed.stamp_ns - running_ns) / NS)
    back = ff.reconverged(cont_ns, 60, "the formation to reconverge after the failsafe")
    _report("selfheal_cont_to_reconverged_s", (back - cont_ns) / NS)
    status = plant_status(ff.procs, h.plant)
    assert status["modes"] == {"OFFBOARD": 4}, status


def test_a_new_ground_station_takes_over_monitor_hold_stop(ff: FaultFleet) -> None:
    ff.require_converged()
    h, tap = ff.h, ff.tap
    # A new ground station (no scenario) finds the fleet: monitor, hold, stop.
    mon = ff.ground_cli("monitor", "--duration", "3")
    assert mon.returncode == 0, mon.stderr
    lines = mon.stdout.splitlines()
    assert any("agents: 4 running" in line and "max |e| 0.0" in line for line in lines), mon.stdout
    print(f"new monitor: {lines[-1]}")
    hold = ff.ground_cli("hold", "--wait-agents", "10")
    held_ns = time.time_ns()
    assert hold.returncode == 0, hold.stdout + hold.stderr
    assert sum(" acked" in line for line in hold.stdout.splitlines()) == 4, hold.stdout
    h.wait_state("holding", timeout_s=10)
    wait_for(lambda: tap.truth()[-1].stamp_ns > held_ns + NS, 10, "1 s of truth after the hold")
    assert max_speed(tap.truth(held_ns), h.ids, held_ns + NS // 5, held_ns + NS) < STILL_M_S
    stop = ff.ground_cli("stop", "--wait-agents", "10")
    assert stop.returncode == 0, stop.stdout + stop.stderr
    h.wait_state("stopped", timeout_s=10)
    status = plant_status(ff.procs, ff.h.plant)
    assert status["modes"] == {"HOLD": 4} and status["armed"] == 4, status


def plant_status(procs: Procs, plant: Child, log_name: str = "plant") -> dict[str, Any]:
    """Ask the plant for a PLANT_STATUS line now (SIGUSR1) and return it parsed."""
    import json

    mark = procs.log(log_name).count("PLANT_STATUS")
    plant.signal(signal.SIGUSR1)
    wait_for(lambda: procs.log(log_name).count("PLANT_STATUS") > mark, 10, "a PLANT_STATUS line")
    line = [x for x in procs.log(log_name).splitlines() if "PLANT_STATUS" in x][-1]
    return json.loads(line.split("PLANT_STATUS", 1)[1])


def test_every_survivor_exits_0_on_sigterm(ff: FaultFleet) -> None:
    from swarm.recording.mcap_io import summarize

    h = ff.h
    codes = {f"agent{i}": ff.procs.stop(p, grace_s=15) for i, p in h.agents.items()}
    codes["recorder"] = ff.procs.stop(ff.recorder, grace_s=20)
    codes["plant"] = ff.procs.stop(h.plant, grace_s=15)
    assert codes == {k: 0 for k in codes}, codes
    killed = {p.name: p.returncode for p in ff.procs.children if p.pid in ff.killed}
    assert set(killed.values()) == {-signal.SIGKILL}, killed
    new = summarize(ff.root / "run.1.mcap")
    assert not new.state.truncated and new.messages > 0
    assert "recorder_summary" in new.metadata
    print("measured:\n" + "\n".join(f"  {k} = {v:.3f}" for k, v in NUMBERS.items()))
