"""Lockstep pieces without processes: the plant's barrier, the sim clock, the link refusal."""

from __future__ import annotations

import threading
import time

import pytest

from agent_proc.__main__ import lockstep_link_problem
from sitl_plant.lockstep import Barrier
from swarm.clock import SIM_EPOCH_NS, LockstepClock, sim_time_ns


def test_barrier_starts_when_all_joined_and_waits_for_every_member():
    b = Barrier(n=3, timeout_s=10.0)
    b.deliver(1, 0, 0, wall=0.0)
    b.deliver(2, 0, 0, wall=0.1)
    assert not b.started and not b.ready(0)
    b.deliver(3, 0, 0, wall=0.2)
    assert b.started and b.ready(0)
    b.stepped(wall=0.3)
    b.deliver(1, 20, 20, wall=0.3)
    b.deliver(2, 20, 20, wall=0.3)
    assert not b.ready(20)
    b.deliver(3, 0, 20, wall=0.3)  # an old tick does not count
    assert not b.ready(20)
    b.deliver(3, 20, 20, wall=0.4)
    assert b.ready(20)


def test_barrier_drops_a_late_member_by_name_and_takes_it_back():
    b = Barrier(n=2, timeout_s=2.0)
    for v in (1, 2):
        b.deliver(v, 0, 0, wall=0.0)
    b.stepped(wall=0.0)
    b.deliver(1, 20, 20, wall=0.1)
    b.check_timeouts(20, wall=1.0)
    assert b.members == {1, 2}
    b.check_timeouts(20, wall=2.5)
    assert b.members == {1} and b.dropped == {2} and b.ready(20)
    assert any("vehicle 2 dropped" in e and "2 s" in e for e in b.events)
    b.deliver(2, 20, 20, wall=2.6)
    assert b.members == {1, 2} and not b.dropped and b.rejoins == 1


def test_barrier_join_timeout_and_liveliness_leave():
    b = Barrier(n=3, timeout_s=1.0)
    b.deliver(1, 0, 0, wall=0.0)
    b.deliver(2, 0, 0, wall=0.0)
    b.check_timeouts(0, wall=0.5)
    assert not b.started
    b.check_timeouts(0, wall=1.5)
    assert b.started and b.dropped == {3} and b.members == {1, 2}
    b.leave(2)
    assert b.members == {1} and b.left == {2}
    assert any("agent 2 is gone" in e for e in b.events)


def test_lockstep_clock_moves_only_forward_and_sleeps_until_reported():
    stop = threading.Event()
    clock = LockstepClock(stop)
    assert clock.now_ns() == SIM_EPOCH_NS
    clock.advance_to(sim_time_ns(40))
    clock.advance_to(sim_time_ns(20))
    assert clock.now_ns() == SIM_EPOCH_NS + 40_000_000
    threading.Timer(0.05, clock.advance_to, (sim_time_ns(60),)).start()
    started = time.monotonic()
    clock.sleep_until_ns(sim_time_ns(60))
    assert clock.now_ns() == sim_time_ns(60) and time.monotonic() - started < 2
    assert not clock.wait_until_ns(sim_time_ns(80), 0.05)
    threading.Timer(0.05, stop.set).start()
    clock.sleep_until_ns(sim_time_ns(1000))  # returns on stop
    assert stop.is_set()


@pytest.mark.parametrize(
    ("connection", "out", "refused"),
    [
        ("udpin:0.0.0.0:14540", ("127.0.0.1", 14580), False),
        ("udpout:127.0.0.1:14580", None, False),
        ("/dev/ttyUSB0", None, True),
        ("tcp:127.0.0.1:5760", None, True),
        ("udpout:10.0.0.7:14580", None, True),
        ("udpin:0.0.0.0:14540", ("plant", 14580), True),
    ],
)
def test_lockstep_refuses_a_real_autopilot_link(connection, out, refused):
    assert bool(lockstep_link_problem(connection, out)) == refused
