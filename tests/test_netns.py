"""Multi-host runs on one machine: one network namespace per service (tests/netns.py).

Every service of docker-compose.yml runs in its own namespace with only lo and one veth to a
private switch (a bridge in a hub namespace), with the very commands of docker-compose.yml
(fleet, output path and duration replaced), through `swarm router` on the switch. Host names
(router, plant, agent{id}) resolve through per-namespace hosts files, as Docker's DNS would.

- test_compose_topology_in_namespaces (issue 8): the paper's square flies and converges, and
  nothing could have used a loopback shortcut (namespaces, devices, routes, router peers).
- test_partition_of_one_agent (issue 9): each agent reaches its vehicle over its own
  point-to-point link (a companion computer's serial line to its autopilot), outside the switch.
  Phase 1 pulls agent 2's switch port only, as a drone losing its radio: agent 2 and its
  neighbours (1, 3) hold naming the right stale neighbour, agent 4 (no neighbour of 2) holds with
  the fleet (the fleet-wide pause),
  the vehicle stays in OFFBOARD; the port comes back and they resume. Phase 2 cuts agent 2's
  port and serial line together (one network carries both in docker-compose): the vehicle
  fails safe; after the restore agent 2 flies the same mission again in OFFBOARD.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path

import msgspec
import numpy as np
import pytest
import yaml
from netns import NET, Topology, process_netns_inode, unavailable_reason
from support import PY, REPO, Child, Procs, wait_for

from swarm.messages import ControlReport, TruthFrame
from swarm.net import keys
from swarm.recording.mcap_io import iter_messages

pytestmark = [pytest.mark.slow, pytest.mark.netns]

AGENTS = (1, 2, 3, 4)
SERVICES = ["router", "recorder", "plant", *(f"agent{i}" for i in AGENTS), "ground"]
ROUTER_PORT = 7447
CONVERGED_M = 0.1  # the launcher's default --converge-tol
CUT = 2  # the agent whose link is cut: neighbours 1 and 3 (edges 1-2, 2-3); agent 4 is not one
NEIGHBOURS = (1, 3)
OTHERS = (4,)
# A gap in the recorded truth longer than this during a partition is the router stall (above).
ROUTER_STALL_S = 1.0
CUT_S = 3.0  # phase 1 of the partition: longer than every timeout at play (0.5 s states, 1 s lease)


@pytest.fixture(scope="module")
def netns_ok() -> None:
    reason = unavailable_reason()
    if reason:
        pytest.skip(reason)


@pytest.fixture(autouse=True)
def _sigterm_cleans_up() -> Iterator[None]:
    """A SIGTERM (e.g. from `timeout`) kills Python without running finally blocks, which would
    leave namespaces and processes behind: make it an interrupt while these tests run."""

    def interrupt(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        yield  # someone else handles SIGTERM already
        return
    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def compose_commands(fleet: str, mcap: Path, duration_s: float) -> dict[str, list[str]]:
    """docker-compose.yml's commands with this test's fleet, recording path and duration.

    The compose router is zenohd; here it is `swarm router` (same port, no scouting)."""
    services = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    out: dict[str, list[str]] = {
        "router": [PY, "-m", "swarm", "router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}", "--no-scouting"]
    }
    for name in SERVICES[1:]:
        argv = list(services[name]["command"])
        assert argv[0] == "python", argv
        argv[0] = PY
        argv[argv.index("--fleet") + 1] = fleet
        if "--out" in argv:
            argv[argv.index("--out") + 1] = str(mcap)
        if "--duration" in argv:
            argv[argv.index("--duration") + 1] = f"{duration_s:g}"
        assert argv[argv.index("--connect") + 1] == f"tcp/router:{ROUTER_PORT}"
        out[name] = argv
    return out


_READY = {
    "router": "listening on",
    "recorder": "recording ",
    "plant": "PLANT_READY",
    "observer": "ready",
}


def _tail(procs: Procs, name: str, lines: int = 25) -> str:
    return "\n".join(procs.log(name).splitlines()[-lines:])


def _start(topo: Topology, procs: Procs, service: str, name: str, argv: list[str], ready: str) -> Child:
    proc = procs.start(name, topo[service].wrap(argv))
    wait_for(lambda: _alive_and(procs, proc, name, ready), 90, f"{name} to be ready ({ready!r} in its log)", 0.1)
    return proc


def start_fleet(topo: Topology, procs: Procs, cmds: dict[str, list[str]], before_ground=None) -> dict[str, Child]:
    """Router, recorder, plant, agents (each until ready), then the ground station."""
    running = {}
    for name in ("router", "recorder", "plant"):
        running[name] = _start(topo, procs, name, name, cmds[name], _READY[name])
    for i in AGENTS:
        # "vehicle i connected": its MAVLink link works; its liveliness token follows at once.
        name = f"agent{i}"
        running[name] = procs.start(name, topo[name].wrap(cmds[name]))
    for i in AGENTS:
        name = f"agent{i}"
        wait_for(
            lambda n=name: _alive_and(procs, running[n], n, "connected on"), 90, f"{name} to reach its vehicle", 0.1
        )
    if before_ground is not None:
        running.update(before_ground())
    running["ground"] = procs.start("ground", topo["ground"].wrap(cmds["ground"]))
    return running


def _alive_and(procs: Procs, proc: Child, name: str, text: str) -> bool:
    if proc.poll() is not None:
        raise AssertionError(f"{name} exited with {proc.returncode}:\n{_tail(procs, name)}")
    return text in procs.log(name)


def stop_in_order(procs: Procs, running: dict[str, Child]) -> dict[str, int | None]:
    """SIGTERM like the launcher: agents and plant first, then the recorder, then the router."""
    order = [n for n in running if n not in ("recorder", "router", "ground")][::-1] + ["recorder", "router"]
    return {name: procs.stop(running[name], grace_s=15) for name in order}


def check_isolation(topo: Topology, running: dict[str, Child], serial: dict[str, set[str]]) -> None:
    """No loopback shortcut: every process sits in its own namespace, each namespace holds lo,
    its switch port (eth0) and its declared serial devices only, and no route leaves it."""
    own = process_netns_inode(os.getpid())
    seen = {}
    for service in SERVICES:
        assert topo.interfaces(service) == sorted({"lo", "eth0"} | serial.get(service, set())), service
        for route in topo.routes(service):
            assert not route.startswith("default"), (service, route)
            assert " dev eth0 " in route or any(f" dev {d} " in route for d in serial.get(service, ())), route
        inode = topo.netns_inode(service)
        assert inode != own, f"{service}'s namespace is the test's own"
        seen[service] = inode
    assert len(set(seen.values())) == len(SERVICES), "every service has its own namespace"
    for name, proc in running.items():
        if proc.poll() is None:
            service = "ground" if name == "observer" else name
            assert process_netns_inode(proc.pid) == seen[service], f"{name} is not in {service}'s namespace"


def _control_and_truth(mcap: Path, fleet: str) -> tuple[dict[int, list[ControlReport]], list[TruthFrame]]:
    controls: dict[int, list[ControlReport]] = {i: [] for i in AGENTS}
    truth = []
    truth_key = keys.plant_truth(fleet)
    control_keys = {keys.agent_control(fleet, i): i for i in AGENTS}
    for topic, _log_ns, _pub_ns, data in iter_messages(mcap, [truth_key, *control_keys]):
        if topic == truth_key:
            truth.append(msgspec.json.decode(data, type=TruthFrame))
        else:
            controls[control_keys[topic]].append(msgspec.json.decode(data, type=ControlReport))
    return controls, truth


def test_compose_topology_in_namespaces(netns_ok, procs: Procs, fleet: str, tmp_path: Path):
    """docker-compose's services, one namespace each, fly the paper's square through the router."""
    mcap = tmp_path / "run.mcap"
    cmds = compose_commands(fleet, mcap, 12)
    started = time.monotonic()
    with Topology(SERVICES) as topo:
        try:
            topo.write_hosts()
            running = start_fleet(topo, procs, cmds)
            check_isolation(topo, running, {})
            peers: set[str] = set()

            def ground_done() -> bool:
                peers.update(topo.tcp_peers(running["router"].pid, ROUTER_PORT))
                return running["ground"].poll() is not None

            wait_for(ground_done, 150, "the ground station's run to finish", poll_s=0.5)
            assert running["ground"].returncode == 0, _tail(procs, "ground", 40)
            codes = stop_in_order(procs, running)
            packets = {s: {d: topo.packets(s, d) for d in ("lo", "eth0")} for s in SERVICES}
        finally:
            procs.close()
    wall_s = time.monotonic() - started
    assert codes == dict.fromkeys(codes, 0), codes
    # Every swarm process reached the router from its own address, over the switch.
    expected = {topo[s].address for s in SERVICES if s != "router"}
    assert expected <= peers, f"router peers {sorted(peers)}, expected {sorted(expected)}"
    assert all(p.startswith(f"{NET}.") for p in peers)
    # Not one packet crossed a loopback interface; every service talked over its cable.
    for service, counts in packets.items():
        assert counts["lo"] == (0, 0), (service, counts)
        assert min(counts["eth0"]) > 1000, (service, counts)

    controls, truth = _control_and_truth(mcap, fleet)
    assert len(truth) > 200 and {v.id for v in truth[-1].vehicles} == set(AGENTS)
    for i in AGENTS:
        running_reports = [c for c in controls[i] if c.t_s is not None and c.t_s > 6.0]
        assert len(running_reports) > 100, f"agent {i}: {len(controls[i])} control reports"
    report_proc = subprocess.run(
        [PY, "-m", "swarm", "report", str(mcap), "--json"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert report_proc.returncode == 0, report_proc.stderr
    report = json.loads(report_proc.stdout)
    form = report["formation"]
    error_m = form["steady_state_max_abs_error_m"]
    assert report["agents"] == len(AGENTS)
    print(f"\nnetns run: steady-state max |e| {error_m} m, machine stalls {form.get('machine_stalls')},"
          f" wall {wall_s:.1f} s")
    # Converged as `swarm run` judges it (outside the machine's stalls when one took it over).
    from swarm.recording.report import convergence_failure

    assert not convergence_failure(form, CONVERGED_M), (convergence_failure(form, CONVERGED_M), form)


# --- issue 9: a partition -----------------------------------------------------------------------


class Watch:
    """The observer's JSON lines (tests/netns.py observe), read incrementally."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self.rows: list[dict] = []

    def poll(self) -> list[dict]:
        if not self.path.exists():
            return self.rows
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        end = data.rfind(b"\n") + 1
        self._offset += end
        self.rows.extend(json.loads(line) for line in data[:end].splitlines() if line)
        return self.rows

    def controls(self, agent: int, since_ns: int = 0) -> list[dict]:
        return [r for r in self.poll() if r["kind"] == "control" and r["agent"] == agent and r["stamp_ns"] >= since_ns]


def _log_time_ns(line: str) -> int:
    """The asctime of a logging line ('2025-01-02 03:04:05,678 ...'), local time, as epoch ns."""
    stamp = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")
    return int(stamp.timestamp() * 1e9)


def _log_lines_since(log: str, text: str, since_ns: int) -> list[str]:
    """Lines containing text logged at or after since_ns (asctime has ms resolution)."""
    out = []
    for line in log.splitlines():
        if text not in line:
            continue
        try:
            if _log_time_ns(line) >= since_ns - 1_000_000:
                out.append(line)
        except ValueError:  # not a logging line (a traceback)
            continue
    return out


def _first(rows: list[dict], pred: Callable[[dict], bool]) -> dict | None:
    return next((r for r in rows if pred(r)), None)


def _plant_status(procs: Procs, index: int) -> dict:
    """The plant's index-th PLANT_STATUS line (0-based), as a dict."""
    lines = [line for line in procs.log("plant").splitlines() if "PLANT_STATUS" in line]
    return json.loads(lines[index].split("PLANT_STATUS", 1)[1])


def _statuses(watch: Watch, agent: int, since_ns: int, until_ns: int | None = None) -> list[dict]:
    return [
        r
        for r in watch.poll()
        if r["kind"] == "status" and r["agent"] == agent and since_ns <= r["stamp_ns"] < (until_ns or 2**63)
    ]


def _between(rows: list[dict], since_ns: int, until_ns: int) -> list[dict]:
    return [r for r in rows if since_ns <= r["stamp_ns"] < until_ns]


def _settled(watch: Watch, agents: tuple[int, ...], since_ns: int, until_ns: int | None = None) -> bool:
    """Each agent ran (no hold) with every edge error small over the last half second before
    until_ns (default now), all of it after since_ns, with at least 20 reports (50 Hz)."""
    until_ns = until_ns or time.time_ns()
    start_ns = until_ns - 500_000_000
    if start_ns < since_ns:
        return False
    for i in agents:
        rows = _between(watch.controls(i, start_ns), start_ns, until_ns)
        if len(rows) < 20 or any(r["holding"] or r["max_abs_error_m"] >= CONVERGED_M for r in rows):
            return False
    return True


def _neighbour_hold_s(watch: Watch, cut_ns: int, restore_ns: int) -> dict[int, float]:
    """Seconds from the cut to each neighbour's first report holding with CUT stale; checks that
    they held, naming CUT alone, until the restore (control reports and status)."""
    out = {}
    for n in NEIGHBOURS:
        first = _first(watch.controls(n, cut_ns), lambda r: r["holding"] and CUT in r["stale"])
        assert first is not None and first["stamp_ns"] < restore_ns, f"agent {n} never named {CUT} stale"
        out[n] = (first["stamp_ns"] - cut_ns) / 1e9
        held = _between(watch.controls(n, first["stamp_ns"]), first["stamp_ns"], restore_ns)
        assert held and all(r["holding"] and r["stale"] == [CUT] for r in held), f"agent {n} stopped holding"
        statuses = _statuses(watch, n, first["stamp_ns"], restore_ns)
        assert statuses and all(r["state"] == "holding" and r["stale"] == [CUT] for r in statuses), statuses[-1:]
    return out


def _not_alive_s(watch: Watch, cut_ns: int) -> float:
    """Seconds from the cut until a neighbour reported CUT not alive (the router dropped its token)."""
    first = min(
        r["stamp_ns"] for n in NEIGHBOURS for r in watch.controls(n, cut_ns) if f"neighbour {CUT} not alive" in r["reason"]
    )
    return (first - cut_ns) / 1e9


def _resume_s(watch: Watch, restore_ns: int, end_ns: int) -> tuple[dict[int, float], dict[int, float]]:
    """Seconds from the restore to each held agent's first running report, and to its first
    running report with small errors (end_ns: when _settled held, checked again here)."""
    running, small = {}, {}
    for i in (*NEIGHBOURS, CUT):
        after = watch.controls(i, restore_ns)
        first_run = _first(after, lambda r: not r["holding"])
        first_small = _first(after, lambda r: not r["holding"] and r["max_abs_error_m"] < CONVERGED_M)
        assert first_run is not None and first_small is not None, f"agent {i} did not resume"
        running[i] = (first_run["stamp_ns"] - restore_ns) / 1e9
        small[i] = (first_small["stamp_ns"] - restore_ns) / 1e9
    assert _settled(watch, (*NEIGHBOURS, CUT), restore_ns, end_ns)
    return running, small


def _truth_gap_s(truth: list[TruthFrame], since_ns: int, until_ns: int) -> float:
    """The longest gap between recorded truth frames over [since, until): the plant publishes one
    every 20 ms and the recorder takes it through the router, so a gap of seconds is the router
    routing nothing (the open defect: tests/test_router_stall.py)."""
    stamps = sorted(f.stamp_ns for f in truth if since_ns <= f.stamp_ns < until_ns)
    edges = [since_ns, *stamps, until_ns]
    return max(b - a for a, b in zip(edges, edges[1:], strict=False)) / 1e9


def _held_still(truth: list[TruthFrame], since_ns: int, until_ns: int) -> float:
    """Max horizontal speed of vehicle CUT over [since, until) from the plant's truth."""
    speeds = [
        float(np.hypot(*v.velocity[:2]))
        for frame in truth
        if since_ns <= frame.stamp_ns < until_ns
        for v in frame.vehicles
        if v.id == CUT
    ]
    assert len(speeds) > 10, f"{len(speeds)} truth samples while held"
    return max(speeds)


def _plant_status_now(procs: Procs, plant: Child) -> dict:
    before = procs.log("plant").count("PLANT_STATUS")
    plant.signal(signal.SIGUSR1)  # the plant logs a PLANT_STATUS line on SIGUSR1
    wait_for(lambda: procs.log("plant").count("PLANT_STATUS") > before, 10, "the plant's status line")
    return _plant_status(procs, before)


def test_partition_of_one_agent(netns_ok, procs: Procs, fleet: str, tmp_path: Path):
    """Phase 1 cuts agent 2's network only (its serial line to the vehicle stays): the vehicle
    must stay in OFFBOARD. Phase 2 cuts its network and serial line together (as one network
    carries both in docker-compose): the vehicle fails safe, and after the restore agent 2 must
    fly again in OFFBOARD, in the same mission."""
    mcap = tmp_path / "run.mcap"
    watch_path = tmp_path / "watch.jsonl"
    cmds = compose_commands(fleet, mcap, 600)  # the test ends the mission itself (SIGTERM)
    zenoh_client = cmds["ground"][cmds["ground"].index("--zenoh-mode"):]
    agent = f"agent{CUT}"
    started = time.monotonic()
    with Topology(SERVICES) as topo:
        try:
            serial: dict[str, set[str]] = {"plant": set()}
            for i in AGENTS:
                link = topo.add_serial("plant", f"agent{i}", f"mav{i}", "mav0")
                topo["plant"].hosts[f"agent{i}"] = link.b_address
                topo[f"agent{i}"].hosts["plant"] = link.a_address
                serial["plant"].add(f"mav{i}")
                serial[f"agent{i}"] = {"mav0"}
            topo.write_hosts()

            def observer() -> dict[str, Child]:
                argv = [PY, str(REPO / "tests" / "netns.py"), "observe", fleet, str(watch_path), *zenoh_client]
                return {"observer": _start(topo, procs, "ground", "observer", argv, _READY["observer"])}

            running = start_fleet(topo, procs, cmds, before_ground=observer)
            check_isolation(topo, running, serial)
            watch = Watch(watch_path)

            def flying() -> bool:
                for name in ("ground", *(f"agent{i}" for i in AGENTS)):
                    _alive_and(procs, running[name], name, "")
                return _settled(watch, AGENTS, 0)

            wait_for(flying, 120, "the formation to fly and converge", poll_s=0.2)
            # Before any cut: nothing used loopback (during a cut the kernel reports unreachable
            # neighbours to local senders with ICMP over lo).
            loopback = {s: topo.packets(s, "lo") for s in SERVICES}

            # Phase 1: pull agent 2's cable at the switch; its serial line stays.
            cut1 = time.time_ns()
            topo.cut(agent)

            def noticed() -> bool:
                # The neighbours hold, first for a stale state, then because the router dropped
                # agent 2's liveliness token; agent 2 logs its own hold.
                for n in NEIGHBOURS:
                    rows = watch.controls(n, cut1)
                    if not rows or f"neighbour {CUT} not alive" not in rows[-1]["reason"]:
                        return False
                return bool(_log_lines_since(procs.log(agent), "holding:", cut1))

            wait_for(noticed, 20, f"agents {NEIGHBOURS} and {CUT} to hold after the cut", poll_s=0.05)
            time.sleep(max(0.0, CUT_S - (time.time_ns() - cut1) / 1e9))  # the partition lasts CUT_S
            restore1 = time.time_ns()
            topo.restore(agent)

            def resumed() -> int | bool:
                now = time.time_ns()
                return _settled(watch, AGENTS, restore1, now) and now

            end1 = wait_for(resumed, 45, "the fleet to resume and converge", poll_s=0.2)
            status1 = _plant_status_now(procs, running["plant"])

            # Phase 2: the whole companion computer drops off (network and serial line).
            cut2 = time.time_ns()
            topo.cut(agent)
            topo.set_link(agent, "mav0", False)

            def failed_safe() -> bool:
                errors = _log_lines_since(procs.log(agent), "-> error", cut2)
                return bool(errors) and all(
                    any(f"neighbour {CUT} not alive" in r["reason"] for r in watch.controls(n, cut2)) for n in NEIGHBOURS
                )

            wait_for(failed_safe, 20, f"agent {CUT} to see its vehicle fail safe", poll_s=0.05)
            restore2 = time.time_ns()
            topo.set_link(agent, "mav0", True)
            topo.restore(agent)

            def back_in_mission() -> bool:
                now = time.time_ns()
                states = [r["state"] for r in _statuses(watch, CUT, restore2)]
                return "running" in states and _settled(watch, AGENTS, restore2, now) and now

            end2 = wait_for(back_in_mission, 45, f"agent {CUT} to fly the mission again", poll_s=0.2)
            status2 = _plant_status_now(procs, running["plant"])

            ground_code = procs.stop(running["ground"], grace_s=20)
            procs.stop(running["observer"])
            codes = stop_in_order(procs, {k: v for k, v in running.items() if k not in ("ground", "observer")})
            serial_packets = {i: topo.packets(f"agent{i}", "mav0") for i in AGENTS}
            agent_log = procs.log(agent)
            ground_log = procs.log("ground")
        finally:
            procs.close()
    wall_s = time.monotonic() - started
    _controls, truth = _control_and_truth(mcap, fleet)
    # The router routes on through both partitions: truth reached the recorder (through the
    # router) with no gap over ROUTER_STALL_S. It once did not, in whole-suite runs only (10 s):
    # the router had inherited the agent's one-worker Zenoh runtime from pytest's environment
    # (tests/test_router_stall.py).
    gaps = {"partition 1": _truth_gap_s(truth, cut1, end1), "partition 2": _truth_gap_s(truth, cut2, end2)}
    stalled = {k: round(v, 2) for k, v in gaps.items() if v > ROUTER_STALL_S}
    assert not stalled, f"the router routed nothing for {stalled} s"
    assert ground_code == 130, ground_log[-2000:]  # SIGTERM: it sends stop to the fleet, exits 130
    assert codes == dict.fromkeys(codes, 0), codes
    assert loopback == dict.fromkeys(SERVICES, (0, 0)), loopback
    assert all(min(n) > 300 for n in serial_packets.values()), serial_packets  # MAVLink went there

    # Phase 1. The neighbours hold naming 2 stale, agent 2 holds (its log: its reports cannot
    # cross the cut), all within 1.5 s; agent 4, no neighbour of 2, holds with the fleet (the
    # fleet-wide pause) without counting 2 stale.
    hold1 = _neighbour_hold_s(watch, cut1, restore1)
    lines = _log_lines_since(agent_log, "holding:", cut1)
    assert lines and _log_time_ns(lines[0]) < restore1, agent_log[-3000:]
    hold1[CUT] = (_log_time_ns(lines[0]) - cut1) / 1e9
    named = {int(n) for n in re.findall(r"neighbour (\d+)", lines[0])}
    assert named and named <= set(NEIGHBOURS), lines[0]
    assert all(t < 1.5 for t in hold1.values()), hold1
    for other in OTHERS:
        window = _between(watch.controls(other, cut1), cut1, restore1)
        assert window and not any(CUT in r["stale"] for r in window), other
        assert any(r["holding"] and r["reason"].startswith("fleet pause") for r in window), other
    not_alive1 = _not_alive_s(watch, cut1)
    running1, small1 = _resume_s(watch, restore1, end1)
    # Vehicle 2 held still (truth from the plant's namespace) and stayed in OFFBOARD: agent 2
    # streamed its hold setpoints over the serial line throughout.
    speed1 = _held_still(truth, cut1 + int((hold1[CUT] + 0.2) * 1e9), restore1)
    assert speed1 < 0.05, speed1
    assert status1["autopilot"].get("offboard_loss", 0) == 0, status1["autopilot"]
    assert status1["modes"] == {"OFFBOARD": len(AGENTS)}, status1["modes"]

    # Phase 2. The vehicle failed safe (one OFFBOARD loss), agent 2 saw it (error), the
    # neighbours held; after the restore agent 2 took off again into OFFBOARD and rejoined the
    # mission with the same t0 (the ground station's rejoin: its liveliness token came back).
    hold2 = _neighbour_hold_s(watch, cut2, restore2)
    assert all(t < 1.5 for t in hold2.values()), hold2
    lines = _log_lines_since(agent_log, "holding:", cut2)
    assert lines and (_log_time_ns(lines[0]) - cut2) / 1e9 < 1.5, agent_log[-3000:]
    error_lines = _log_lines_since(agent_log, f"vehicle {CUT}: no heartbeat", cut2)
    assert error_lines and _log_time_ns(error_lines[0]) < restore2, agent_log[-3000:]
    error2_s = (_log_time_ns(error_lines[0]) - cut2) / 1e9
    speed2 = _held_still(truth, cut2 + 1_000_000_000, restore2)  # HOLD mode after 0.5 s of silence
    assert speed2 < 0.05, speed2
    assert status2["autopilot"].get("offboard_loss", 0) == 1, status2["autopilot"]
    assert status2["modes"] == {"OFFBOARD": len(AGENTS)}, status2["modes"]
    back = _first(_statuses(watch, CUT, restore2), lambda r: r["state"] == "running")
    others_t0 = {r["t0_ns"] for n in NEIGHBOURS for r in _statuses(watch, n, restore2, end2)}
    assert back is not None and others_t0 == {back["t0_ns"]}, (back, others_t0)
    rejoin2_s = (back["stamp_ns"] - restore2) / 1e9
    running2, small2 = _resume_s(watch, restore2, end2)
    assert "rejoined the mission (same t0)" in ground_log, ground_log[-2000:]

    def fmt(d: dict[int, float]) -> str:
        return ", ".join(f"{k}: {v:.2f}" for k, v in sorted(d.items()))

    print(
        f"\npartition 1 (network only, {(restore1 - cut1) / 1e9:.2f} s): hold after [{fmt(hold1)}] s, "
        f"token dropped after {not_alive1:.2f} s; after restore running [{fmt(running1)}] s, "
        f"|e| < {CONVERGED_M} m [{fmt(small1)}] s; vehicle {CUT} max speed {speed1:.3f} m/s"
        f"\npartition 2 (network + serial, {(restore2 - cut2) / 1e9:.2f} s): hold after [{fmt(hold2)}] s, "
        f"agent {CUT} error after {error2_s:.2f} s; after restore agent {CUT} running (rejoined) "
        f"{rejoin2_s:.2f} s, running [{fmt(running2)}] s, |e| small [{fmt(small2)}] s"
        f"\nwall {wall_s:.1f} s"
    )
