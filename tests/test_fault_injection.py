"""Message loss and delay: the agents' receive-side fault injection (`--fault-drop 0.2`,
`--fault-delay-ms 50`) on a real fleet (SITL plant + 4 agent processes), paper's square.

Each fault gets its own fleet (the flags are per process, for the whole run); the harness
uploads, takes off and starts in-process (no ground-station subprocess: cheaper, same wire).
Each run must converge and then stay converged: the 90th percentile of the per-frame max |e|
(truth) over a 6 s steady-state window below INJECTED_TOL_M = 0.1 m, twice the clean tolerance:
an agent extrapolates every neighbour state to the control instant with the state's own
velocity, so what 50 ms of age (or a lost state, i.e. 40 ms more age) leaves is the
acceleration term a*age^2/2 (the breathing square's vertices accelerate at up to ~6.4 m/s^2:
~1 cm at 50 ms) plus the loop's reaction to commands it sees late; both are centimetres.

The two runs are each other's control that the injection really happened (and each agent reports
its injected losses in AgentStatus.dropped["injected_drop"]): the delayed run's data age is >= 50 ms and the
lossy run's is not, and the lossy run uses fewer of its neighbours' states than the delayed one
(every delayed state still arrives; measured 10-18% fewer). bench/bench_faults.py produces the table
clean vs 20% loss vs 50 ms delay.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from harness import FleetHarness
from support import Procs, new_fleet
from test_faults import (
    MACHINE_FREEZE_S,
    NS,
    SCENARIO,
    Tap,
    describe,
    wait_reconverged,
    window_metrics,
    window_quantile_m,
)

pytestmark = pytest.mark.slow

INJECTED_TOL_M = 0.1
WINDOW_S = 6.0
DROP_RATIO = 0.2
DELAY_MS = 50.0
FAULTS = {
    "drop": ["--fault-drop", str(DROP_RATIO)],
    "delay": ["--fault-delay-ms", f"{DELAY_MS:g}"],
}


@dataclass
class InjectedRun:
    fault: str
    converged_after_t0_s: float
    p90_m: float
    max_m: float
    text: str
    data_age_p50_s: float
    used_state_fraction: float  # of a neighbour's published states, how many a tick used
    injected_drops: dict[int, int]  # per agent, from its last status


def _used_state_fraction(h: FleetHarness, tap: Tap, since_ns: int, until_ns: int) -> float:
    """Over every (agent, neighbour) pair: the fraction of the neighbour's states published in
    the window (as the harness received them, unfaulted) that some tick of the agent used."""
    published: dict[int, set[int]] = {}
    for st in h.states():
        if since_ns <= st.stamp_ns <= until_ns:
            published.setdefault(st.agent_id, set()).add(st.seq)
    used: dict[tuple[int, int], set[int]] = {}
    for r in tap.controls(since_ns=since_ns):
        if r.stamp_ns <= until_ns + NS // 2:
            for n in r.neighbours:
                used.setdefault((r.agent_id, n.agent_id), set()).add(n.seq)
    total = hit = 0
    for (_agent, nb), seqs in used.items():
        pub = published.get(nb, set())
        total += len(pub)
        hit += len(pub & seqs)
    assert total > 0, "no neighbour states in the window"
    return hit / total


def _fly(procs: Procs, fault: str) -> InjectedRun:
    with FleetHarness(procs, scenario=SCENARIO, fleet=new_fleet(f"inj{fault}"),
                      agent_args=FAULTS[fault]) as h:
        tap = Tap(h.session, h.fleet)
        try:
            h.start_plant()
            h.start_agents()
            h.wait_state("waiting_config")
            h.upload()
            h.takeoff()
            t0 = h.start()
            conv = wait_reconverged(tap, h.configs, t0, t0, 40, f"convergence with {fault}",
                                    tol_m=INJECTED_TOL_M)
            start, end = conv + NS, conv + int((1 + WINDOW_S) * NS)
            for _attempt in range(3):
                h.wait_mission_time((end - t0) / NS + 0.3)
                m = window_metrics(tap, h.configs, t0, start, end)
                if m.longest_stall_s < MACHINE_FREEZE_S:
                    break
                # The machine froze for most of the staleness timeout: agents held on stale
                # states (as they must) and the window measures the machine. Reconverged, the
                # next window measures the fault again.
                print(f"{fault}: the machine froze {m.longest_stall_s:.2f} s in the window; measuring again")
                back = wait_reconverged(tap, h.configs, t0, end, 40, f"reconvergence with {fault}",
                                        tol_m=INJECTED_TOL_M)
                start, end = back + NS, back + int((1 + WINDOW_S) * NS)
            ages = [r.timing.data_age_s for r in tap.controls(since_ns=start) if r.stamp_ns <= end]
            return InjectedRun(
                fault=fault,
                converged_after_t0_s=(conv - t0) / NS,
                p90_m=window_quantile_m(m),
                max_m=m.raw_steady_state_max_abs_error_m,
                text=describe(m),
                data_age_p50_s=float(np.median(ages)),
                used_state_fraction=_used_state_fraction(h, tap, start, end),
                injected_drops={i: h.status(i).dropped.get("injected_drop", 0) for i in h.ids},
            )
        finally:
            tap.close()


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, InjectedRun]]:
    out = {}
    for fault in FAULTS:
        procs = Procs(tmp_path_factory.mktemp(f"inject_{fault}"))
        try:
            out[fault] = _fly(procs, fault)
        finally:
            procs.close()
        r = out[fault]
        print(f"{fault}: converged {r.converged_after_t0_s:.2f} s after t0; {r.text};"
              f" data age p50 {1e3 * r.data_age_p50_s:.1f} ms; used states {r.used_state_fraction:.3f}")
    yield out


def test_formation_converges_with_20_percent_state_loss(runs: dict[str, InjectedRun]) -> None:
    r = runs["drop"]
    assert r.p90_m < INJECTED_TOL_M, r.text


def test_formation_converges_with_50_ms_added_delay(runs: dict[str, InjectedRun]) -> None:
    r = runs["delay"]
    assert r.p90_m < INJECTED_TOL_M, r.text


def test_the_faults_were_really_injected(runs: dict[str, InjectedRun]) -> None:
    drop, delay = runs["drop"], runs["delay"]
    # Delay: every input is at least 50 ms old at the control instant; without it, ~10 ms.
    assert delay.data_age_p50_s >= DELAY_MS / 1e3
    assert drop.data_age_p50_s < DELAY_MS / 1e3
    # Loss: a fifth of the states never reach the loop (delayed ones all do). Not exactly a
    # fifth fewer used: without loss some states are superseded within a tick anyway, and
    # how many depends on the box's load during each run (measured ratios 0.82-0.90).
    # Each agent counts the states its injection dropped: with 2-3 neighbours at 50 Hz a fifth
    # is 20-30 states/s, and the run lasts more than 8 s after the upload.
    print(f"injected drops per agent: {drop.injected_drops}")
    assert all(n > 100 for n in drop.injected_drops.values()), drop.injected_drops
    assert not any(delay.injected_drops.values()), delay.injected_drops
    ratio = drop.used_state_fraction / delay.used_state_fraction
    print(f"used-state ratio drop/delay: {ratio:.3f} (at most {1 - DROP_RATIO:g} of what arrives)")
    # Printed, not asserted: a machine stall makes the delayed run supersede states too (seen
    # 0.82-1.005); the agents' own injected_drop counts above are the proof.
