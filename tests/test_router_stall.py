"""One blackholed client of a `swarm router` must not stall the others (tests/router_stall.py).

A router host, four client hosts exchanging states at 50 Hz with the agents' status at 5 Hz
(every client subscribes to every status: the router must forward that reliable traffic to the
dead one too), a commander sending a fleet command every 0.5 s; client 2's cable is pulled for
6 s (its TCP peer vanishes without FIN or RST). The healthy clients' longest state gap stays at
40-50 ms on this 2-core VM, also with two CPU burners and 30 kB statuses at 50 Hz.

The stall this test was written for (whole-suite runs only, 2.5-10 s: ~1 s after the cut the
router routed nothing to anyone, not even keep-alives) was the router's Zenoh runtime: pytest
had imported agent_proc.__main__, which set the agent's one-worker ZENOH_RUNTIME (tx, rx, net
handed over to app) in pytest's own environment, and every router the suite started inherited
it. On that runtime the close of the dead transport (its 1 s lease, then a 2.5 s flush into the
dead socket) holds the only worker. `python tests/router_stall.py --router-env
ZENOH_RUNTIME=<the agent's old runtime>` reproduces it alone (2.52, 2.52, 2.52 s). A TX worker
of its own was not enough (2.5-5 s in 3 of 4 trials on a loaded machine: the flush also holds
the RX worker that saw the lease expire); TX on one worker and RX on two, with acc and net
handed over to app, passed 7 of 7 and then stalled 3 of 6 (and in the S8 rehearsal). The agents
now run Zenoh's default runtime, written out in agent_proc.AGENT_ENVIRONMENT (0 of 6 alternating
with that one).
What the cut does cost: the router drops client 2's routes and liveliness token 3.5 s after the
cut (its 1 s lease, then the flush: the router's own 10 s lease / 4).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from netns import unavailable_reason
from router_stall import run_trial

from agent_proc import AGENT_ENVIRONMENT

pytestmark = [pytest.mark.slow, pytest.mark.netns]

# The router as it ships (Zenoh's default runtime) and on the agent's own runtime: an agent in
# peer mode pushes to a vanished neighbour as this router pushes to the vanished client.
RUNTIMES = {"zenoh-default": {}, "agent": {"ZENOH_RUNTIME": AGENT_ENVIRONMENT["ZENOH_RUNTIME"]}}


@pytest.mark.parametrize("runtime", sorted(RUNTIMES))
def test_a_blackholed_client_does_not_stall_the_router(tmp_path: Path, runtime: str):
    reason = unavailable_reason()
    if reason:
        pytest.skip(reason)
    trial = run_trial(tmp_path, mode="cut", clients=4, victim=2, warm_s=3.0, cut_s=6.0,
                      router_env=RUNTIMES[runtime])
    print(f"\nblackout of client 2 for {trial.cut_s:g} s: healthy state gap {trial.state_gap_s:.3f} s"
          f" (before the cut {trial.warm_state_gap_s:.3f} s), status gap {trial.status_gap_s:.3f} s,"
          f" token gone after {trial.token_drop_s} s, {trial.commands} commands,"
          f" stops {trial.stop_s}, router errors {trial.router_errors}")
    assert trial.warm_state_gap_s < 0.5, trial
    # The fleet's traffic flows on: states, statuses, commands and their acks.
    assert trial.state_gap_s < 0.5 and trial.silent_s < 0.5, trial
    assert trial.status_gap_s < 1.0, trial
    assert not trial.slow_puts, trial.slow_puts
    assert trial.commands >= 4 and not trial.commands_missing, trial
    # The dead client's token went within its lease plus the router's flush (1 + 2.5 s with
    # Zenoh's default router lease).
    assert all(t is not None and t < 4.5 for t in trial.token_drop_s), trial.token_drop_s
    # Every process stopped on SIGTERM. The cut one may report its session close timing out
    # (exit 1 after Zenoh's 10 s close timeout: with the router's default 10 s lease it had not
    # yet lost its router when it was stopped).
    healthy = {k: v for k, v in trial.stop_codes.items() if k != f"c{trial.victim}"}
    assert healthy == dict.fromkeys(healthy, 0), (trial.stop_codes, trial.stop_s)
    assert trial.stop_codes.get(f"c{trial.victim}") in (0, 1), (trial.stop_codes, trial.stop_s)
