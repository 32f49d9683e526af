"""Bad input, live: garbage on every Zenoh key of a flying fleet, and garbage MAVLink at an
agent's vehicle port, while the formation flies the paper's square.

One module-scoped fleet: recorder + SITL plant + 4 agents + a ground-station monitor (plain
output) as real processes, the mission driven by the harness. The tests run in file order:
  1. tests/garbage.py spray_garbage on every key of the layout (states, controls, statuses,
     acks, active configs, commands, design, truth) plus garbage config uploads, for 3 s:
     every process survives, the agents count exactly what they must (every command and
     every upload garbage; neighbour-state garbage up to their ring's capacity), the plant
     counts the command garbage, and the formation stays within the clean tolerance;
  2. MAVLink datagrams at agent 1's port (where vehicle 1 sends its telemetry): random bytes,
     truncated and bit-flipped packets, unknown message ids, packets with wrong target ids or
     from foreign system ids (3000/s, 60 per vehicle packet), then a moderate flood (10k/s),
     then a heavy one (100k/s for 1.5 s): agent 1 keeps flying and counts every datagram it
     read (the bridge drops what does not come from its vehicle's address unparsed);
  3. every process exits 0 on SIGTERM;
  4. the recorder too, having recorded every garbage payload as it crossed the wire (it says
     how many it could not read).
"""

from __future__ import annotations

import random
import re
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from garbage import spray_garbage
from harness import FleetHarness
from support import PY, Procs, new_fleet, wait_for
from test_faults import (
    CLEAN_TOL_M,
    MACHINE_FREEZE_S,
    NS,
    SCENARIO,
    Tap,
    describe,
    plant_status,
    wait_reconverged,
    window_metrics,
    window_quantile_m,
)

from swarm.messages import AgentStatus
from swarm.net import keys

pytestmark = pytest.mark.slow

SPRAY_S = 3.0
MAVLINK_MIXED_S = 2.0
MIXED_RATE_PER_S = 3000.0  # 60 bad datagrams per telemetry packet of the vehicle
FLOOD_S = 1.5
MODERATE_FLOOD_PER_S = 10_000.0
HEAVY_FLOOD_PER_S = 100_000.0


@dataclass
class LiveFleet:
    h: FleetHarness
    procs: Procs
    root: Path
    tap: Tap
    recorder: Any
    monitor: Any
    t0_ns: int
    converged_ns: int
    sprayed: Counter[str] = field(default_factory=Counter)

    def within_clean_tolerance(self, start_ns: int, end_ns: int, label: str) -> float:
        wait_for(lambda: self.tap.truth() and self.tap.truth()[-1].stamp_ns > end_ns,
                 (end_ns - time.time_ns()) / NS + 15, "truth up to the end of the window")
        m = window_metrics(self.tap, self.h.configs, self.t0_ns, start_ns, end_ns)
        print(f"{label}: {describe(m)}; longest machine stall {1e3 * m.longest_stall_s:.0f} ms")
        if m.longest_stall_s >= MACHINE_FREEZE_S:
            # The machine froze about as long as the 0.5 s staleness timeout: the agents held
            # on stale states, as they must, and the window measures the machine. Insist on
            # what must follow instead: every agent back in the mission and reconverged.
            print(f"{label}: the machine froze {m.longest_stall_s:.2f} s: waiting for the fleet to recover")
            self.wait_all_running("every agent running again after the freeze")
            wait_reconverged(self.tap, self.h.configs, self.t0_ns, time.time_ns(), 30,
                             f"reconvergence after the freeze ({label})")
            return window_quantile_m(m)
        assert window_quantile_m(m) < CLEAN_TOL_M, f"{label}: {describe(m)}"
        return window_quantile_m(m)

    def statuses_after(self, since_ns: int) -> dict[int, AgentStatus]:
        """A status of every agent stamped after since_ns (they come at 2 Hz)."""
        wait_for(lambda: all((st := self.h.status(i)) is not None and st.stamp_ns > since_ns
                             for i in self.h.ids), 10, "fresh statuses")
        return {i: self.h.status(i) for i in self.h.ids}  # type: ignore[misc]

    def wait_all_running(self, what: str, timeout_s: float = 20.0) -> None:
        """Until a fresh status of every agent says running (one that held resumes by itself)."""
        wait_for(lambda: {st.state for st in self.statuses_after(time.time_ns()).values()} == {"running"},
                 timeout_s, what)

    def all_alive(self) -> None:
        """Every process but the recorder (judged on its own by the last test) still runs."""
        dead = {p.name: p.returncode for p in self.procs.children
                if p.poll() is not None and p.name != "recorder"}
        assert not dead, f"processes died: {dead}"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveFleet]:
    root = tmp_path_factory.mktemp("live_garbage")
    procs = Procs(root)
    try:
        with FleetHarness(procs, scenario=SCENARIO, fleet=new_fleet("live")) as h:
            tap = Tap(h.session, h.fleet)
            try:
                recorder = procs.start(
                    "recorder",
                    [PY, "-m", "swarm", "record", "--fleet", h.fleet,
                     "--out", str(root / "run.mcap"), "--scenario", str(SCENARIO)],
                )
                h.start_plant()
                h.start_agents()
                h.wait_state("waiting_config")
                monitor = procs.start("monitor", [PY, "-m", "ground_station", "monitor",
                                                  "--fleet", h.fleet])
                wait_for(lambda: "recording " in procs.log("recorder"), 30, "the recorder")
                h.upload()
                h.takeoff()
                t0 = h.start()
                conv = wait_reconverged(tap, h.configs, t0, t0, 40, "the formation to converge")
                yield LiveFleet(h, procs, root, tap, recorder, monitor, t0, conv)
            finally:
                tap.close()
    finally:
        procs.close()


def test_garbage_on_every_key_is_counted_dropped_and_harmless(live: LiveFleet) -> None:
    h = live.h
    # The clean reference: 4 s from 1 s after convergence (its tail is not steady state).
    clean_end = max(live.converged_ns + 5 * NS, time.time_ns())
    live.within_clean_tolerance(clean_end - 4 * NS, clean_end, "clean, before the spray")
    before = live.statuses_after(clean_end)
    plant_before = plant_status(live.procs, h.plant)["zenoh_drops"]

    sent: Counter[str] = Counter()
    spray_start = time.time_ns()
    seed = 0
    while time.time_ns() < spray_start + int(SPRAY_S * NS):
        sent.update(spray_garbage(h.session, h.fleet, h.ids, rounds=2, seed=seed))
        seed += 1
        time.sleep(0.05)
    spray_end = time.time_ns()
    live.sprayed.update(sent)
    print(f"sprayed {sum(sent.values())} garbage payloads on {len(sent)} keys in"
          f" {(spray_end - spray_start) / NS:.1f} s ({seed} bursts)")

    live.within_clean_tolerance(spray_start, spray_end + NS // 2, "during the spray")
    live.all_alive()
    wait_for(lambda: time.time_ns() > spray_end + NS, 5, "the last garbage to be handled")
    # Every agent running (one that held through a machine freeze resumes by itself).
    live.wait_all_running("every agent running after the spray")
    after = live.statuses_after(time.time_ns())

    cmd_key = keys.fleet_cmd(h.fleet)
    for i in h.ids:
        delta = Counter(after[i].dropped)
        delta.subtract(before[i].dropped)
        state_garbage = sum(sent[keys.agent_state(h.fleet, n)] for n in _neighbours(h, i))
        print(f"agent {i} dropped {dict(+delta)} (sent: {sent[cmd_key]} commands,"
              f" {sent[keys.agent_config(h.fleet, i)]} uploads, {state_garbage} neighbour states)")
        # Commands and uploads reach their callbacks one by one: every one is counted.
        assert delta["FleetCommand"] == sent[cmd_key]
        assert delta["AgentConfig"] == sent[keys.agent_config(h.fleet, i)]
        # Neighbour states go through a 64-deep ring drained every tick: garbage that a newer
        # sample overwrote in between is gone uncounted, the rest is counted.
        assert 0 < delta["AgentState"] <= state_garbage
    plant_after = plant_status(live.procs, h.plant)["zenoh_drops"]
    plant_delta = plant_after.get("FleetCommand", 0) - plant_before.get("FleetCommand", 0)
    print(f"plant zenoh_drops {plant_after}")
    assert plant_delta == sent[cmd_key]


def _neighbours(h: FleetHarness, agent: int) -> set[int]:
    cfg = h.configs[agent]
    return {e.head if e.tail == agent else e.tail for e in cfg.edges}


def mavlink_garbage(rng: random.Random) -> dict[str, Callable[[], bytes]]:
    """Makers of bad datagrams for vehicle 1's telemetry port, by kind."""
    from swarm.mavlink.link import mavlink as _mavlink  # noqa: I001, F401  (sets MAVLINK20 first)
    from swarm.mavlink.px4 import OFFBOARD as PX4_OFFBOARD
    from pymavlink import mavutil

    vehicle = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stranger = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)

    def valid(mav: Any) -> bytes:
        kind = rng.randrange(3)
        if kind == 0:
            return mav.local_position_ned_encode(
                rng.randrange(1 << 31), *(rng.uniform(-50, 50) for _ in range(6))).pack(mav)
        if kind == 1:
            return mav.heartbeat_encode(2, 12, 1 | 128, PX4_OFFBOARD, 4).pack(mav)
        return mav.attitude_encode(rng.randrange(1 << 31), *(rng.uniform(-3, 3) for _ in range(6))).pack(mav)

    def unknown_id() -> bytes:
        body = rng.randbytes(rng.randrange(1, 40))
        header = bytes([0xFD, len(body), 0, 0, rng.randrange(256), 1, 1]) + (0xEEEE).to_bytes(3, "little")
        return header + body + rng.randbytes(2)

    def wrong_target() -> bytes:
        # Well-formed, from the vehicle's own id, but addressed to another system (99).
        if rng.random() < 0.5:
            return vehicle.command_ack_encode(400, 0, 0, 0, 99, 1).pack(vehicle)
        return vehicle.set_position_target_local_ned_encode(
            0, 7, 1, 1, 3527, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0).pack(vehicle)

    def flipped() -> bytes:
        data = bytearray(valid(vehicle))
        data[rng.randrange(1, len(data))] ^= 1 << rng.randrange(8)
        return bytes(data)

    def truncated() -> bytes:
        packet = valid(vehicle)
        return packet[: rng.randrange(1, len(packet))]

    return {
        "random": lambda: rng.choice([b"\xfd", b"\xfe", b""]) + rng.randbytes(rng.randrange(1, 280)),
        "truncated": truncated,
        "bit_flipped": flipped,
        "unknown_msgid": unknown_id,
        "wrong_target": wrong_target,
        "foreign_sysid": lambda: valid(stranger),
    }


def send_paced(port: int, make: Callable[[], bytes], rate_per_s: float, seconds: float) -> int:
    """Send make() datagrams to 127.0.0.1:port at rate_per_s for seconds; returns the count."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds:
            while sent < rate_per_s * elapsed:
                sock.sendto(make(), ("127.0.0.1", port))
                sent += 1
            time.sleep(0.0005)
    finally:
        sock.close()
    return sent


def own_state_age_ms(tap: Tap, agent: int, lo_ns: int, hi_ns: int) -> str:
    ages = [(r.stamp_ns - r.own_state.stamp_ns) / 1e6 for r in tap.controls(agent, lo_ns)
            if r.stamp_ns <= hi_ns]
    if not ages:
        return "no control reports"
    return f"p50 {np.median(ages):.0f} p99 {np.percentile(ages, 99):.0f} max {max(ages):.0f} ms"


def _flood(live: LiveFleet, rate_per_s: float, label: str) -> tuple[int, int]:
    """Flood agent 1's port with random junk; returns (start, end) ns. Prints its effects."""
    rng = random.Random(int(rate_per_s))
    junk = [mavlink_garbage(rng)["random"]() for _ in range(64)]
    cycle = iter(junk * 10**6)
    start = time.time_ns()
    sent = send_paced(live.h.agent_base, lambda: next(cycle), rate_per_s, FLOOD_S)
    end = time.time_ns()
    print(f"{label}: {sent} datagrams in {(end - start) / NS:.1f} s ({sent / FLOOD_S:.0f}/s);"
          f" agent 1 own-state age {own_state_age_ms(live.tap, 1, start, end + NS // 2)}")
    m = window_metrics(live.tap, live.h.configs, live.t0_ns, start, end + NS // 2)
    print(f"during the {label}: {describe(m)}")
    return start, end


def _mavlink_bad(live: LiveFleet, since_ns: int) -> int:
    """Agent 1's MAVLink drops of every kind (bad data, foreign address/system/ack)."""
    dropped = live.statuses_after(since_ns)[1].dropped
    return sum(v for k, v in dropped.items() if k.startswith("mavlink_"))


def test_mavlink_garbage_at_the_agents_port_is_survived(live: LiveFleet) -> None:
    h = live.h
    port = h.agent_base + 1 - 1  # vehicle 1 sends its telemetry there; agent 1 reads it
    rng = random.Random(7)
    makers = mavlink_garbage(rng)
    bad_before = _mavlink_bad(live, time.time_ns())
    sent: Counter[str] = Counter()

    def mixed() -> bytes:
        kind = rng.choice(list(makers))
        sent[kind] += 1
        return makers[kind]()

    start = time.time_ns()
    send_paced(port, mixed, MIXED_RATE_PER_S, MAVLINK_MIXED_S)
    mixed_end = time.time_ns()
    print(f"MAVLink garbage sent to port {port}: {dict(sent)}; agent 1 own-state age"
          f" {own_state_age_ms(live.tap, 1, start, mixed_end)}")
    live.within_clean_tolerance(start, mixed_end + NS // 2, "during the mixed MAVLink garbage")
    bad_mixed = _mavlink_bad(live, mixed_end + NS // 2) - bad_before

    # A moderate flood (what the reader keeps up with): flying on, back within the tolerance.
    _flood_start, flood_end = _flood(live, MODERATE_FLOOD_PER_S, "moderate flood")
    back = wait_reconverged(live.tap, h.configs, live.t0_ns, flood_end, 20,
                            "reconvergence after the moderate flood")
    print(f"reconverged {(back - flood_end) / NS:.2f} s after the moderate flood")
    live.all_alive()
    after = live.statuses_after(flood_end + NS // 2)[1]
    assert after.state == "running", (after.state, after.last_error)
    states = {s.state for s in h.status_log() if s.agent_id == 1 and s.stamp_ns >= start}
    bad_total = _mavlink_bad(live, flood_end + NS // 2) - bad_before
    print(f"agent 1: MAVLink drops +{bad_mixed} for the mixed garbage, +{bad_total} in all;"
          f" states {sorted(states)}; dropped {after.dropped}")
    # Every datagram came from an address that is not the vehicle's: each is dropped unparsed
    # and counted (mavlink_foreign_address), whatever it holds. The pacing sender's count is
    # what was sent; the kernel may drop some of a flood before the agent reads it.
    mixed_sent = sum(sent.values())
    assert 0.5 * mixed_sent <= bad_mixed <= mixed_sent, (bad_mixed, mixed_sent)
    assert bad_total > bad_mixed
    assert states <= {"running", "holding"}


def test_a_heavy_mavlink_flood_leaves_the_formation_flying(live: LiveFleet) -> None:
    from test_faults import RECONVERGED_TOL_M, heal_agents

    h = live.h
    try:
        start, end = _flood(live, HEAVY_FLOOD_PER_S, "heavy flood")
        wait_for(lambda: time.time_ns() > end + 4 * NS, 10, "4 s after the flood")
        m = window_metrics(live.tap, h.configs, live.t0_ns, start, end + NS // 2)
        st = h.status(1)
        print(f"agent 1 after the heavy flood: {st.state if st else '?'} {st.last_error if st else ''}")
        assert st is not None and st.state == "running", (st.state, st.last_error) if st else None
        # The flood (100k datagrams/s from this process) loads the machine itself: a window
        # that is mostly stalls is judged outside them.
        if m.stall_excluded_fraction >= 0.5:
            assert m.steady_state_max_abs_error_m < RECONVERGED_TOL_M, describe(m)
        else:
            assert window_quantile_m(m) < RECONVERGED_TOL_M, describe(m)
        live.all_alive()
    finally:
        heal_agents(h, live.t0_ns)
        wait_reconverged(live.tap, h.configs, live.t0_ns, time.time_ns(), 40,
                         "reconvergence after the heavy flood")


def test_every_process_exits_0_on_sigterm(live: LiveFleet) -> None:
    h = live.h
    h.wait_state("running", timeout_s=30)

    def monitor_says_4_running() -> bool:
        lines = [x for x in live.procs.log("monitor").splitlines() if " | agents: " in x]
        return bool(lines) and "agents: 4 running" in lines[-1]

    wait_for(monitor_says_4_running, 10, "the monitor to show 4 agents running")
    h.command("stop")  # the mission ends here in the recording (the report's window)
    codes = {"monitor": live.procs.stop(live.monitor, grace_s=15)}
    codes.update({f"agent{i}": live.procs.stop(p, grace_s=15) for i, p in h.agents.items()})
    codes["plant"] = live.procs.stop(h.plant, grace_s=15)
    assert codes == {k: 0 for k in codes}, codes


def test_the_recorder_survived_and_recorded_every_garbage_payload(live: LiveFleet) -> None:
    from swarm.formation.scenario import load_scenario
    from swarm.recording.mcap_io import summarize
    from swarm.recording.report import build_report

    h = live.h
    code = live.procs.stop(live.recorder, grace_s=20)
    log = live.procs.log("recorder")
    assert code == 0, log[-600:]
    bad = {m[1]: int(m[2]) for m in re.finditer(r"^\s+(\S+)\s+\d+\s+\d+\s+\d+\s+(\d+)$", log, re.M)}
    print(f"recorder: undecodable per topic {({k: v for k, v in bad.items() if v})}")
    assert sum(bad.values()) > 0
    summary = summarize(live.root / "run.mcap")
    assert not summary.state.truncated
    # Every sprayed payload crossed the wire and was recorded as it was (plus the real ones).
    for key in (keys.fleet_cmd(h.fleet), keys.plant_truth(h.fleet), keys.agent_state(h.fleet, 1)):
        assert summary.channels[key].count >= live.sprayed[key] > 0, key
    # And the report reads such a recording: the garbage is counted, the formation measured.
    report = build_report(live.root / "run.mcap", scenario=load_scenario(SCENARIO))
    form = report["formation"]
    print(f"report: steady-state max |e| {form['steady_state_max_abs_error_m']:.4f} m,"
          f" machine stalls {form['machine_stalls']}; undecodable {report.get('messages_total')}")
    # Measured despite the garbage (the window also holds the floods: rms, not the maximum).
    assert form["rms_error_m"] < CLEAN_TOL_M, form
