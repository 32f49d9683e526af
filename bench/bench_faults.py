"""Faults: the numbers of the faults issue, measured on real fleets of the paper's square.

Every run is what `swarm run` starts (swarm.commands.run.plan_commands: recorder, SITL plant,
4 agents, `swarm-ground run`), plus one Zenoh session here that watches the plant's truth,
the agents' control reports and statuses and their liveliness tokens. Two kinds of rows:

steady_state (one per mode and repeat): clean, 20% receive-side state loss
  (`--fault-drop 0.2`) and 50 ms added delay (`--fault-delay-ms 50`) on every agent; a
  mission of --duration seconds; from the recording, swarm.recording.report's
  formation.steady_state_max_abs_error_m and rms_error_m (last half of the mission); from the
  live truth, the p50/p90 of the per-frame max |e| over the same half (robust to the box's
  scheduler stalls, which set the maximum on a loaded machine); the control reports' data age.

process (one per fault and repeat, on one long clean mission):
  agent_sigkill   agent 2 SIGKILLed: vehicle 2 still (truth, horizontal speed < 5 cm/s),
                  neighbours 1 and 3 holding (their first control report holding for 2),
                  liveliness token gone; restarted with the same id: running again (the ground
                  station's rejoin, same t0) and reconverged (max |e| < 0.1 m for 1 s)
  agent_sigstop   agent 3 SIGSTOPped: lease expiry seen here, vehicle 3 still, neighbours
                  1, 2, 4 holding; SIGCONT: running again and reconverged
  recorder_sigkill  the recorder SIGKILLed: `swarm recover` on its file, seconds lost
                  (kill time - last log time of the recovered file)
  ground_sigkill  the ground station SIGKILLed: the fleet's p90 max |e| over the next 5 s

    swarm bench faults [--duration 30] [--repeat 1] [--skip-injection]
                       [--skip-process] [--keep DIR] [--json] [--results FILE]
Writes bench/results/faults.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import PY, REPO, RESULTS, emit, stop_on_sigterm, write_rows
from bench.tables import faults_summary_rows, faults_table
from swarm.formation.scenario import bundled
from swarm.process import Child, ProcessGroup

__all__ = ["main", "Fleet", "steady_state_row", "process_rows", "MODES", "REQUIRED_KEYS"]

NS = 1_000_000_000
SCENARIO = bundled("paper_square.toml")
MODES: dict[str, list[str]] = {
    "clean": [],
    "drop_0.2": ["--fault-drop", "0.2"],
    "delay_50ms": ["--fault-delay-ms", "50"],
}
REQUIRED_KEYS = ("kind",)
RECONVERGED_TOL_M = 0.1
RECONVERGED_HOLD_S = 1.0
STILL_M_S = 0.05
NEIGHBOURS = {1: (2, 3, 4), 2: (1, 3), 3: (1, 2, 4), 4: (1, 3)}  # the paper's square


class Fleet:
    """One run (recorder, plant, agents, ground station `run`) and a watching session."""

    def __init__(self, out: Path, mission_s: float, agent_args: list[str] | None = None) -> None:
        from swarm.formation.design import design_formation
        from swarm.formation.plan import make_agent_configs
        from swarm.formation.scenario import load_scenario

        self.out = out
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.fleet = f"bf{os.getpid()}_{uuid.uuid4().hex[:6]}"
        self.mission_s = mission_s
        self.agent_args = list(agent_args or [])
        scn = load_scenario(SCENARIO)
        self.configs = dict(make_agent_configs(scn, design_formation(scn), self.fleet, 1))
        self.edges = sorted({(e.edge, e.tail, e.head, e.d_star_m) for c in self.configs.values()
                             for e in c.edges})
        self.spec = next(iter(self.configs.values())).scaling
        self.group = ProcessGroup(self.logs, cwd=REPO)
        self.children: dict[str, Child] = {}  # the latest child of each name
        self._raw: dict[str, list[bytes]] = {"truth": [], "control": [], "status": []}
        self._decoded: dict[str, list[Any]] = {"truth": [], "control": [], "status": []}
        self._cursor = {"truth": 0, "control": 0, "status": 0}
        self._lock = threading.Lock()
        self.session: Any = None
        self.agents_alive: Any = None
        self.t0_ns = 0
        self._subs: list[Any] = []
        self.healed: list[str] = []

    # --- processes ---------------------------------------------------------------------------

    def argv(self) -> dict[str, list[str]]:
        from sitl_plant.testing import free_udp_base
        from swarm.commands.run import RunPlan, plan_commands
        from swarm.net import transport

        base = free_udp_base(8)
        plan = RunPlan(
            scenario=SCENARIO, out=self.out, fleet=self.fleet, duration_s=self.mission_s,
            agents=sorted(self.configs), zenoh=transport.ZenohOptions(), router_endpoint=None,
            agent_port_base=base, plant_port_base=base + 4,
        )
        self.agent_port_base = base
        return {c.name: list(c.argv) for c in plan_commands(plan)}

    def start_child(self, name: str, argv: list[str]) -> Child:
        child = self.group.start(name, argv)
        self.children[name] = child
        return child

    def log(self, name: str) -> str:
        return self.group.log(name)

    def stop_child(self, name: str, timeout_s: float = 10.0) -> int | None:
        """CONT + TERM to the child's group, KILL after timeout_s (swarm.process)."""
        return self.children[name].stop(timeout_s)

    def __enter__(self) -> Fleet:
        try:
            self._start()
        except BaseException:
            self.__exit__()  # `with` does not call __exit__ when __enter__ raises
            raise
        return self

    def _start(self) -> None:
        from swarm.net import keys, transport

        self.session = transport.open_session(transport.ZenohOptions())
        s, f = self.session, self.fleet
        for name, key in (("truth", keys.plant_truth(f)), ("control", keys.all_agent_controls(f)),
                          ("status", keys.all_agent_status(f))):
            raw = self._raw[name]
            self._subs.append(s.declare_subscriber(key, lambda smp, raw=raw: raw.append(
                smp.payload.to_bytes())))
        self.agents_alive = transport.LivelinessWatcher(s, f, "agent")
        argv = self.argv()
        self.commands = argv
        self.start_child("recorder", argv["recorder"])
        self.start_child("plant", argv["plant"])
        _wait(lambda: "PLANT_READY" in self.log("plant"), 60, "the plant")
        for i in sorted(self.configs):
            self.start_child(f"agent{i}", argv[f"agent{i}"] + self.agent_args)
        _wait(lambda: self.agents_alive.alive() >= {str(i) for i in self.configs}, 90, "the agents")
        _wait(lambda: "recording " in self.log("recorder"), 30, "the recorder")
        self.start_child("ground", argv["ground"])
        _wait(lambda: self._mission_t0(), 120, "every agent running")
        self.t0_ns = self._mission_t0() or 0

    def __exit__(self, *_exc: object) -> None:
        """Stop every child (ground station first, recorders last), then the session."""
        names = list(self.children)
        order = ([n for n in names if n.startswith("ground")] + [n for n in names if n.startswith("agent")]
                 + [n for n in names if n.startswith("plant")] + [n for n in names if n.startswith("recorder")])
        for name in order:
            self.stop_child(name, 20.0 if name.startswith("recorder") else 10.0)
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self.agents_alive is not None:
            self.agents_alive.close()
            self.agents_alive = None
        if self.session is not None:
            self.session.close()
            self.session = None

    # --- what the session saw ----------------------------------------------------------------

    def _drain(self, name: str) -> list[Any]:
        """Decode what arrived since the last call (callbacks only append bytes)."""
        from swarm.errors import WireError
        from swarm.messages import AgentStatus, ControlReport, TruthFrame, decode

        kind = {"truth": TruthFrame, "control": ControlReport, "status": AgentStatus}[name]
        with self._lock:
            raw, out = self._raw[name], self._decoded[name]
            end = len(raw)
            for payload in raw[self._cursor[name]:end]:
                try:
                    out.append(decode(payload, kind))
                except WireError:
                    continue
            self._cursor[name] = end
            return list(out)

    def truth(self, since_ns: int = 0) -> list[Any]:
        return [f for f in self._drain("truth") if f.stamp_ns >= since_ns]

    def controls(self, since_ns: int = 0) -> list[Any]:
        return [r for r in self._drain("control") if r.stamp_ns >= since_ns]

    def latest_status(self) -> dict[int, Any]:
        out: dict[int, Any] = {}
        for st in self._drain("status"):
            out[st.agent_id] = st
        return out

    def _mission_t0(self) -> int | None:
        st = self.latest_status()
        if set(st) != set(self.configs) or any(s.state != "running" for s in st.values()):
            return None
        t0s = {s.mission_t0_ns for s in st.values()}
        return t0s.pop() if len(t0s) == 1 else None

    def running_again(self, agent: int, since_ns: int, settle_s: float = 3.0) -> int | None:
        """Start of the agent's final streak of "running" (mission t0) statuses after since_ns,
        once the latest is settle_s past since_ns (a resumed agent reports "running" for a
        tick before it sees its vehicle in HOLD)."""
        log = sorted((st for st in self._drain("status") if st.agent_id == agent and st.stamp_ns > since_ns),
                     key=lambda st: st.stamp_ns)
        if not log or log[-1].stamp_ns < since_ns + settle_s * NS:
            return None
        first = None
        for st in log:
            ok = st.state == "running" and st.mission_t0_ns == self.t0_ns
            first = (first or st.stamp_ns) if ok else None
        return first

    def heal(self, agent: int) -> None:
        """Take an agent out of "error" back into the mission: takeoff, ready, start(t0)."""
        from swarm.messages import FleetCommand
        from swarm.net import transport

        def command(kind: str, t0_ns: int | None = None) -> None:
            cmd = FleetCommand(cmd_id=uuid.uuid4().hex, kind=kind, issued_ns=time.time_ns(),  # type: ignore[arg-type]
                               t0_ns=t0_ns, targets=[agent])
            acks = transport.send_command(self.session, self.fleet, cmd, [agent], timeout_s=5.0, retries=3)
            if agent not in acks or not acks[agent].ok:
                raise RuntimeError(f"{kind} to agent {agent}: {acks}")

        command("takeoff")
        _wait(lambda: (st := self.latest_status().get(agent)) is not None and st.state == "ready",
              60, f"agent {agent} ready")
        command("start", self.t0_ns)

    def errors(self, frames: list[Any]) -> tuple[np.ndarray, np.ndarray]:
        """(stamp ns, max over edges |e_k|) per truth frame, sorted."""
        from swarm.formation import scaling

        rows = []
        for fr in frames:
            t = (fr.stamp_ns - self.t0_ns) / NS
            pos = {v.id: np.asarray(v.position[:2]) for v in fr.vehicles}
            s = float(scaling.s_of_t(self.spec, t))
            e = [abs(np.linalg.norm(pos[a] - pos[b]) - (1 + s) * d) for _k, a, b, d in self.edges]
            rows.append((fr.stamp_ns, max(e)))
        rows.sort()
        arr = np.array(rows, dtype=float).reshape(-1, 2)
        return arr[:, 0].astype(np.int64), arr[:, 1]

    def reconverged(self, since_ns: int) -> int | None:
        stamps, err = self.errors(self.truth(since_ns))
        if stamps.size == 0:
            return None
        bad = np.flatnonzero(err >= RECONVERGED_TOL_M)
        first = int(bad[-1]) + 1 if bad.size else 0
        if first >= stamps.size or stamps[-1] - stamps[first] < RECONVERGED_HOLD_S * NS:
            return None
        return int(stamps[first])

    def still_since(self, vehicle: int, since_ns: int, until_ns: int) -> int | None:
        sel = sorted((f for f in self.truth(since_ns) if f.stamp_ns <= until_ns), key=lambda f: f.stamp_ns)
        speeds = [np.hypot(*next(v for v in f.vehicles if v.id == vehicle).velocity[:2]) for f in sel]
        moving = [k for k, sp in enumerate(speeds) if sp >= STILL_M_S]
        first = moving[-1] + 1 if moving else 0
        return sel[first].stamp_ns if first < len(sel) else None

    def first_hold(self, agent: int, culprit: int, since_ns: int) -> int | None:
        for r in sorted(self.controls(since_ns), key=lambda r: r.stamp_ns):
            if r.agent_id == agent and r.holding and culprit in r.stale_neighbours:
                return r.stamp_ns
        return None

    def quantiles(self, start_ns: int, end_ns: int) -> dict[str, float]:
        _stamps, err = self.errors([f for f in self.truth(start_ns) if f.stamp_ns <= end_ns])
        return {
            "p50_max_abs_error_m": float(np.median(err)),
            "p90_max_abs_error_m": float(np.percentile(err, 90)),
            "max_abs_error_m": float(err.max()),
            "frames": int(err.size),
        }


def _wait(cond: Any, timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(poll_s)
    raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")


def _s(a_ns: int | None, b_ns: int) -> float | None:
    return None if a_ns is None else (a_ns - b_ns) / NS


# --- rows ------------------------------------------------------------------------------------


def steady_state_row(mode: str, duration_s: float, out: Path) -> dict[str, Any]:
    """One mission of duration_s with the mode's agent flags; the report's and our numbers."""
    from swarm.recording.report import build_report

    with Fleet(out, duration_s, MODES[mode]) as fl:
        _wait(lambda: fl.children["ground"].poll() is not None, duration_s + 120, "the mission end")
        half = fl.t0_ns + int(duration_s / 2 * NS)
        live = fl.quantiles(half, fl.t0_ns + int(duration_s * NS))
        ages = [r.timing.data_age_s for r in fl.controls(half)]
        ground_code = fl.children["ground"].returncode
    report = build_report(out / "run.mcap")
    form = report["formation"]
    agent_logs = [p.read_text(errors="replace") for p in (out / "logs").glob("agent*.log")]
    in_error = sum("-> error" in text for text in agent_logs)
    return {
        "kind": "steady_state",
        "mode": mode,
        "agent_flags": " ".join(MODES[mode]),
        "duration_s": duration_s,
        # A run the box broke (an agent stalled past the offboard-loss timer goes to "error",
        # the mission then fails) measures the box: valid=False, left out of the summary.
        "valid": ground_code == 0 and in_error == 0,
        "ground_exit": ground_code,
        "agents_in_error": in_error,
        "hold_episodes": sum(text.count("holding:") for text in agent_logs),
        "steady_state_max_abs_error_m": form["steady_state_max_abs_error_m"],
        "rms_error_m": form["rms_error_m"],
        "settling_time_s": form["settling_time_s"],
        **live,
        "data_age_ms_p50": 1e3 * float(np.median(ages)) if ages else None,
        "load_avg_1m": os.getloadavg()[0],
    }


def process_rows(out: Path, repeat: int, emit_row: Any = lambda _row: None) -> list[dict[str, Any]]:
    """The process faults in sequence on one long clean mission; emit_row sees each row as
    it is measured (so a later failure keeps the earlier ones)."""
    rows: list[dict[str, Any]] = []

    def add(row: dict[str, Any]) -> None:
        rows.append(row)
        emit_row(row)

    with Fleet(out, 3600.0) as fl:
        try:
            for k in range(repeat):
                add(_agent_sigkill(fl, k))
                add(_agent_sigstop(fl, k))
            add(_recorder_sigkill(fl))
            add(_ground_sigkill(fl))
        finally:
            add({"kind": "process", "fault": "machine_stalls", "healed_by_hand": list(fl.healed)})
    return rows


def _converged(fl: Fleet) -> None:
    # An agent a machine stall left in "error" recovers by itself (it re-engages its vehicle
    # and rejoins with the same t0); one still in error after 15 s is put back by hand and
    # counted (healed_by_hand), so one stall does not end the benchmark.
    try:
        _wait(lambda: all(st.state != "error" for st in fl.latest_status().values()), 15,
              "agents in error to recover by themselves")
    except RuntimeError:
        pass
    for aid, st in fl.latest_status().items():
        if st.state == "error":
            fl.healed.append(f"agent {aid}: {st.last_error}")
            fl.heal(aid)
    _wait(lambda: fl._mission_t0() == fl.t0_ns, 60, "every agent running")
    now = time.time_ns()
    _wait(lambda: fl.reconverged(now - NS // 2), 60, "the formation converged")


def _agent_sigkill(fl: Fleet, k: int) -> dict[str, Any]:
    _converged(fl)
    name = "agent2" if k == 0 else f"agent2_restart{k}"
    fl.agents_alive.events()
    kill_ns = time.time_ns()
    fl.children[name].signal(signal.SIGKILL)
    fl.children[name].wait(10)
    gone = _wait(lambda: next((ns for i, alive, ns in fl.agents_alive.events() if i == "2" and not alive),
                              None), 10, "agent 2's token to go")
    time.sleep(1.5)
    restart_ns = time.time_ns()
    row = {
        "kind": "process", "fault": "agent_sigkill", "repeat": k,
        "token_gone_s": _s(gone, kill_ns),
        "vehicle_still_s": _s(fl.still_since(2, kill_ns, restart_ns), kill_ns),
        **{f"neighbour{n}_hold_s": _s(fl.first_hold(n, 2, kill_ns), kill_ns) for n in NEIGHBOURS[2]},
    }
    fl.start_child(f"agent2_restart{k + 1}", fl.commands["agent2"])
    running = _wait(lambda: fl.running_again(2, restart_ns), 90, "agent 2 to rejoin")
    back = _wait(lambda: fl.reconverged(restart_ns), 90, "reconvergence")
    row |= {"restart_to_running_s": _s(running, restart_ns), "restart_to_reconverged_s": _s(back, restart_ns)}
    return row


def _agent_sigstop(fl: Fleet, k: int) -> dict[str, Any]:
    _converged(fl)
    proc = fl.children["agent3"]
    fl.agents_alive.events()
    hang_ns = time.time_ns()
    proc.signal(signal.SIGSTOP)
    try:
        gone = _wait(lambda: next((ns for i, alive, ns in fl.agents_alive.events() if i == "3" and not alive),
                                  None), 10, "agent 3's lease to expire")
        time.sleep(0.5)
        until = time.time_ns()
    finally:
        proc.signal(signal.SIGCONT)
    cont_ns = time.time_ns()
    row = {
        "kind": "process", "fault": "agent_sigstop", "repeat": k,
        "lease_detection_s": _s(gone, hang_ns),
        "vehicle_still_s": _s(fl.still_since(3, hang_ns, until), hang_ns),
        **{f"neighbour{n}_hold_s": _s(fl.first_hold(n, 3, hang_ns), hang_ns) for n in NEIGHBOURS[3]},
    }
    try:
        running = _wait(lambda: fl.running_again(3, cont_ns), 30, "agent 3 back")
    except RuntimeError:
        st = fl.latest_status().get(3)
        if st is None or st.state != "error":
            raise
        # Not back by itself within 30 s (it should be): do it here and say so.
        row["stuck_in_error"] = st.last_error
        fl.healed.append(f"agent 3 after SIGCONT: {st.last_error}")
        fl.heal(3)
        running = None
    back = _wait(lambda: fl.reconverged(cont_ns), 90, "reconvergence")
    row |= {"sigcont_to_running_s": _s(running, cont_ns), "sigcont_to_reconverged_s": _s(back, cont_ns)}
    return row


def _recorder_sigkill(fl: Fleet) -> dict[str, Any]:
    from swarm.recording.mcap_io import summarize

    _converged(fl)
    proc = fl.children["recorder"]
    kill_ns = time.time_ns()
    proc.signal(signal.SIGKILL)
    proc.wait(10)
    mcap = fl.out / "run.mcap"
    done = subprocess.run(["nice", "-n", "10", PY, "-m", "swarm", "recover", str(mcap)],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    row: dict[str, Any] = {"kind": "process", "fault": "recorder_sigkill", "recover_exit": done.returncode}
    if done.returncode == 0:
        recovered = summarize(mcap.with_name("run.recovered.mcap"))
        row |= {"lost_s": (kill_ns - (recovered.end_ns or 0)) / NS, "recovered_messages": recovered.messages}
    fl.start_child("recorder_restart", fl.commands["recorder"])
    return row


def _ground_sigkill(fl: Fleet) -> dict[str, Any]:
    _converged(fl)
    proc = fl.children["ground"]
    kill_ns = time.time_ns()
    proc.signal(signal.SIGKILL)
    proc.wait(10)
    _wait(lambda: fl.truth() and fl.truth()[-1].stamp_ns > kill_ns + 5 * NS, 20, "5 s of truth")
    q = fl.quantiles(kill_ns, kill_ns + 5 * NS)
    states = sorted({st.state for st in fl.latest_status().values()})
    return {"kind": "process", "fault": "ground_sigkill", "states_after": states, **q}


# --- entry point -----------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="swarm bench faults", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per steady-state mission")
    parser.add_argument("--repeat", type=int, default=1, help="repeats of every row")
    parser.add_argument("--skip-injection", action="store_true", help="no clean/loss/delay rows")
    parser.add_argument("--skip-process", action="store_true", help="no process-fault rows")
    parser.add_argument("--keep", type=Path, default=None, help="keep the run directories here")
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    parser.add_argument("--results", type=Path, default=RESULTS / "faults.json")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    stop_on_sigterm()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_faults_"))
    root.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if not args.skip_injection:
        for k in range(args.repeat):
            for mode in MODES:
                try:
                    row = steady_state_row(mode, args.duration, root / f"{mode}_{k}")
                except (RuntimeError, OSError) as exc:  # the box broke the run: say so, go on
                    row = {"kind": "steady_state", "mode": mode, "valid": False, "failure": str(exc)}
                row["repeat"] = k
                rows.append(row)
                emit(row, args.json)
    if not args.skip_process:
        def keep(row: dict[str, Any]) -> None:
            rows.append(row)
            emit(row, args.json)

        try:
            process_rows(root / "process", args.repeat, keep)
        except (RuntimeError, OSError) as exc:
            rows.append({"kind": "process", "fault": "aborted", "failure": str(exc)})
            emit(rows[-1], args.json)
    rows += faults_summary_rows(rows, MODES)
    command = "swarm bench faults " + " ".join(sys.argv[1:] if argv is None else argv)
    write_rows(args.results, rows, command.strip())
    if not args.json:
        print(faults_table(rows))
        print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
