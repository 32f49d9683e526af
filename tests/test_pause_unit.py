"""The fleet-wide pause's pure part (swarm.formation.pause): several FleetClocks exchanging
their messages as the agents do, with chosen delays and losses."""

from __future__ import annotations

import pytest

from swarm.formation.pause import FleetClock, snap_up
from swarm.messages import PauseWish, decode, encode

T0 = 1_000_000_000_000
P = 20_000_000  # 50 Hz
MARGIN = 5 * P


def _fleet(n: int = 4) -> dict[int, FleetClock]:
    return {i: FleetClock(i, T0, P, MARGIN) for i in range(1, n + 1)}


def _tick(clocks, k, causes, *, deliver=lambda src, dst, k: True, inbox=None):
    """One tick k for every clock: each decides on the messages of the previous ticks it was
    delivered, then publishes; returns {id: view}."""
    now = T0 + k * P
    views = {}
    for i, c in clocks.items():
        for msg in inbox.pop(i, []) if inbox is not None else []:
            c.observe(msg)
        views[i] = c.step(now, causes.get(i, ""))
    for i, c in clocks.items():
        msg = decode(encode(c.message(now, k)), PauseWish)  # over the wire
        for j in clocks:
            if j != i and deliver(i, j, k):
                inbox.setdefault(j, []).append(msg)
    return views


def test_snap_up_is_on_the_grid():
    assert snap_up(T0, T0, P) == T0
    assert snap_up(T0 + 1, T0, P) == T0 + P
    assert snap_up(T0 + 3 * P, T0, P) == T0 + 3 * P


def test_one_stale_neighbour_pauses_every_clock_and_all_resume_together_where_they_stopped():
    clocks, inbox = _fleet(), {}
    seen = []
    for k in range(0, 200):
        causes = {2: "neighbours [3] stale or lost"} if 50 <= k < 100 else {}
        seen.append(_tick(clocks, k, causes, inbox=inbox))
    # Agent 2 holds at once, every other one tick later (one message), all at mission tick 50.
    assert seen[50][2].paused and not seen[50][1].paused
    assert all(v.paused and v.mission_ns == 50 * P for v in seen[51].values())
    # Standing clock during the pause; agent 2 clears at tick 100: resume at 100 + 5 ticks.
    for k in range(51, 105):
        assert all(v.paused and v.mission_ns == 50 * P for v in seen[k].values()), k
    assert all(v.resume_at_ns == T0 + 105 * P for v in seen[101].values())
    for k in range(105, 200):
        assert all(not v.paused and v.mission_ns == (50 + k - 105) * P for v in seen[k].values()), k
    assert all(c.anchor_ns == T0 + 105 * P and c.anchor_mission_ns == 50 * P for c in clocks.values())


def test_a_late_listener_goes_back_to_the_earliest_onset_and_resumes_on_the_same_clock():
    clocks, inbox = _fleet(), {}
    def late(src, dst, k):
        return not (dst == 4 and 50 <= k < 60)  # agent 4 hears nothing for 10 ticks
    seen = [_tick(clocks, k, {1: "ground hold"} if 50 <= k < 80 else {}, deliver=late, inbox=inbox)
            for k in range(0, 150)]
    assert not seen[55][4].paused and seen[61][4].paused and seen[61][4].mission_ns == 50 * P
    assert len({(c.anchor_mission_ns, c.anchor_ns) for c in clocks.values()}) == 1
    assert {v.mission_ns for v in seen[-1].values()} == {seen[-1][1].mission_ns}


def test_a_clear_heard_late_still_resumes_on_the_common_clock():
    clocks, inbox = _fleet(), {}
    def lost(src, dst, k):
        return not (dst == 3 and 100 <= k < 120)  # 3 hears no clear for 20 ticks
    seen = [_tick(clocks, k, {1: "ground hold", 2: "ground hold"} if 50 <= k < 100 else {},
                  deliver=lost, inbox=inbox) for k in range(0, 200)]
    assert seen[110][3].paused and not seen[110][1].paused  # 3 held longer ...
    assert seen[150][3].mission_ns == seen[150][1].mission_ns  # ... on the same clock


def test_the_earliest_of_several_wishes_sets_the_frozen_mission_time():
    clocks, inbox = _fleet(), {}
    def causes(k):
        return {**({3: "neighbours [4] stale or lost"} if 40 <= k < 70 else {}),
                            **({1: "neighbours [2] stale or lost"} if 42 <= k < 90 else {})}
    seen = [_tick(clocks, k, causes(k), inbox=inbox) for k in range(0, 160)]
    assert all(v.mission_ns == 40 * P for v in seen[60].values())
    assert all(not v.paused and v.mission_ns == 40 * P + (150 - 95) * P for v in seen[150].values())


def test_a_dead_wisher_is_forgotten_and_the_fleet_resumes_once_after_the_fallback():
    clocks, inbox = _fleet(), {}
    for k in range(0, 60):
        _tick(clocks, k, {2: "neighbours [3] stale or lost"} if k >= 50 else {}, inbox=inbox)
    del clocks[2]  # agent 2 dies while wishing; nobody else wishes
    for c in clocks.values():
        c.forget(2)
    inbox = {j: [m for m in msgs if m.agent_id != 2] for j, msgs in inbox.items()}
    seen = [_tick(clocks, k, {}, inbox=inbox) for k in range(60, 100)]
    assert all(v.paused for v in seen[0].values())
    assert all(not v.paused for v in seen[-1].values())
    assert len({(c.anchor_mission_ns, c.anchor_ns) for c in clocks.values()}) == 1


def test_the_neighbours_of_a_dead_agent_keep_the_fleet_paused_until_it_is_back():
    clocks, inbox = _fleet(), {}
    for k in range(0, 300):
        causes = {1: "neighbours [2] stale or lost", 3: "neighbours [2] stale or lost"} if 50 <= k < 250 else {}
        views = _tick(clocks, k, causes, inbox=inbox)
        if 52 <= k < 250:
            assert all(v.paused for v in views.values())
    assert all(not v.paused for v in views.values())


def test_a_rejoining_clock_takes_the_fleet_clock_from_any_message():
    clocks, inbox = _fleet(3), {}
    for k in range(0, 200):
        _tick(clocks, k, {1: "ground hold"} if 20 <= k < 70 else {}, inbox=inbox)
    fresh = FleetClock(4, T0, P, MARGIN)
    assert not fresh.heard
    fresh.observe(clocks[1].message(T0 + 199 * P, 1))
    assert fresh.heard
    assert fresh.step(T0 + 200 * P, "").mission_ns == clocks[1].step(T0 + 200 * P, "").mission_ns


def test_messages_of_another_mission_and_own_messages_are_ignored():
    c = FleetClock(1, T0, P, MARGIN)
    other = FleetClock(2, T0 + P, P, MARGIN)
    other.step(T0 + 10 * P, "ground hold")
    assert not c.observe(other.message(T0 + 10 * P, 1))
    assert not c.observe(c.message(T0, 1))
    assert not c.step(T0 + 11 * P, "").paused


def test_step_is_idempotent_for_the_same_instant():
    c = FleetClock(1, T0, P, MARGIN)
    a = c.step(T0 + 10 * P, "ground hold")
    b = c.step(T0 + 10 * P, "ground hold")
    assert a == b and a.paused and a.mission_ns == 10 * P


def test_a_paused_clock_takes_no_resume_from_an_agent_with_a_stale_view():
    clocks, inbox = _fleet(3), {}
    for k in range(0, 60):
        _tick(clocks, k, {1: "neighbours [3] stale or lost"} if k >= 50 else {}, inbox=inbox)
    # Agent 3 comes back from a freeze believing nobody wishes: it "resumes" on its own.
    rogue = FleetClock(3, T0, P, MARGIN)
    rogue.step(T0 + 55 * P, "neighbours [1] stale or lost")
    rogue.step(T0 + 56 * P, "")
    rogue.step(T0 + 70 * P, "")
    msg = rogue.message(T0 + 70 * P, 1)
    assert msg.anchor_ns > T0
    clocks[2].observe(msg)
    view = clocks[2].step(T0 + 71 * P, "")
    assert view.paused and clocks[2].anchor_ns == T0 and view.mission_ns == 50 * P


def test_the_report_finds_each_pause_and_ignores_a_resume_announced_alone():
    from swarm.recording.pause_report import mission_time, pause_episodes

    clocks, inbox, sent = _fleet(), {}, []
    for k in range(0, 200):
        _tick(clocks, k, {2: "neighbours [3] stale or lost"} if 50 <= k < 100 else {}, inbox=inbox)
        sent += [c.message(T0 + k * P, k) for c in clocks.values()]
    rogue = FleetClock(3, T0, P, MARGIN)  # agent 3 back from a freeze, alone in its view
    rogue.step(T0 + 60 * P, "neighbours [1] stale or lost")
    rogue.step(T0 + 61 * P, "")
    rogue.step(T0 + 70 * P, "")
    sent.append(rogue.message(T0 + 70 * P, 999))
    (p,) = pause_episodes(sent, T0)
    assert p["agent"] == 2 and p["cause"] == "neighbours [3] stale or lost" and p["agents"] == [2, 3]
    assert p["start_s"] == 50 * P / 1e9 and p["end_s"] == 105 * P / 1e9 and p["mission_s"] == 50 * P / 1e9
    m = mission_time([0.5, 1.5, 2.5, 3.0], [p])
    assert list(m) == [0.5, 1.0, 1.0 + (2.5 - 2.1), 1.0 + (3.0 - 2.1)]


@pytest.mark.parametrize("back_at", [123, 126])
def test_an_agent_back_from_a_freeze_resumes_on_the_fleet_clock(back_at):
    """The message order of the lockstep SIGSTOP run that left agent 2 one period off (seen in
    the suite's R3 and reproduced with the plant at --speed max): agent 2 freezes in its tick
    123; 1 and 3 hold for it from 124 (the fleet stands at 124). Back, agent 2 finishes tick 123
    on its stale view (1 and 3 not alive in it), wishes, clears at 130 and resumes alone at 135:
    nobody heard that private pause, its own anchor is now 135. Its messages reach the fleet
    only at 400, together with the fleet's reaching it; 1 and 3 clear at 420. The fleet took
    2's wish (since 123, cleared after their anchor t0) as the earliest onset, agent 2 did not
    (cleared before its own anchor): the same messages, two minima. Each paused clock's
    message says where it stands, and every clock takes the lowest of those it holds, so all
    resume on one clock. back_at = 126 (seen in a later run, its stale tick after the fleet's
    onset): its private pause stood at 126 and its private resume made that its floor; the
    standing times of the fleet's paused clocks take it down to 124 all the same."""
    clocks = _fleet()
    inbox: dict[int, list[PauseWish]] = {}
    held: list[PauseWish] = []  # agent 2's messages while the others cannot hear it
    sent: list[PauseWish] = []  # what the recorder gets

    def publish(i: int, k: int, to: list[int]) -> None:
        msg = decode(encode(clocks[i].message(T0 + k * P, k)), PauseWish)
        sent.append(msg)
        for j in to:
            inbox.setdefault(j, []).append(msg)

    def step(i: int, k: int, cause: str = ""):
        for msg in inbox.pop(i, []):
            clocks[i].observe(msg)
        return clocks[i].step(T0 + k * P, cause)

    for k in range(0, 123):
        _tick(clocks, k, {}, inbox=inbox)
    rest = [1, 3, 4]
    for k in range(123, 400):  # agent 2 frozen: the fleet goes on without it
        for i in rest:
            step(i, k, "neighbours [2] stale or lost" if i in (1, 3) and k >= 124 else "")
        for i in rest:
            publish(i, k, [j for j in rest if j != i])
    assert all(clocks[i].paused and clocks[i].frozen_ns == 124 * P for i in rest)
    inbox.pop(2, None)  # what the fleet said meanwhile never reached agent 2
    for k in range(back_at, 136):  # agent 2 back, alone on its stale view
        step(2, k, "neighbours [1, 3] stale or lost" if k < 130 else "")
        held.append(decode(encode(clocks[2].message(T0 + k * P, k)), PauseWish))
    assert not clocks[2].paused and clocks[2].anchor_ns == T0 + 135 * P
    for j in rest:
        inbox.setdefault(j, []).extend(held)
    views = {}
    for k in range(400, 500):  # one fleet again: everyone hears everyone, 1 and 3 clear at 420
        for i in clocks:
            causes = "neighbours [2] stale or lost" if i in (1, 3) and k < 420 else ""
            views[i] = step(i, k, causes)
        for i in clocks:
            publish(i, k, [j for j in clocks if j != i])
    anchors = {i: (c.anchor_mission_ns, c.anchor_ns) for i, c in clocks.items()}
    assert len(set(anchors.values())) == 1, anchors
    assert len({v.mission_ns for v in views.values()}) == 1
    assert not any(v.paused for v in views.values())
    # The report names the fleet's pause for agent 2, not agent 2's wish from its stale view.
    from swarm.recording.pause_report import pause_episodes

    (p,) = pause_episodes(sent + held, T0)
    assert p["agent"] == 1 and p["cause"] == "neighbours [2] stale or lost" and p["start_s"] == 124 * P / 1e9, p
    assert p["agents"] == [1, 2, 3] and p["end_s"] == 425 * P / 1e9, p


def test_a_pause_for_a_silent_neighbour_coasts_until_its_vehicle_fails_safe_then_holds():
    """Agent 1 wishes for neighbour 2, silent since tick 100 (its last state), whose vehicle flies
    its last setpoint for 0.5 s (25 ticks, from 2's messages): every clock coasts until tick
    125 and holds after; the mission clock runs through the coast (the vehicles fly the
    mission's motion, to first order) and stands where they stop."""
    loss = 25 * P
    clocks = {i: FleetClock(i, T0, P, MARGIN, setpoint_loss_ns=loss) for i in range(1, 5)}
    inbox: dict[int, list[PauseWish]] = {}
    for k in range(0, 101):
        _tick(clocks, k, {}, inbox=inbox)
    assert clocks[1].coast_until({2: T0 + 100 * P}) == T0 + 125 * P
    assert clocks[1].coast_until({7: T0 + 100 * P}) == T0 + 125 * P  # unknown agent: our own loss time
    views = []
    for k in range(101, 160):
        cause = "neighbours [2] stale or lost" if k < 150 else ""
        # Agent 1's own wish, with its coast (the agent's tick does this; _tick then repeats it).
        clocks[1].step(T0 + k * P, cause, clocks[1].coast_until({2: T0 + 100 * P}))
        views.append(_tick({i: c for i, c in clocks.items() if i != 2}, k, {1: cause}, inbox=inbox))
    by_k = {k: v for k, v in zip(range(101, 160), views, strict=True)}
    assert by_k[101][1].paused and by_k[101][1].coasting(T0 + 101 * P)
    assert all(by_k[k][i].coasting(T0 + k * P) for k in range(102, 126) for i in (1, 3, 4))
    assert not any(by_k[k][i].coasting(T0 + k * P) for k in range(126, 150) for i in (1, 3, 4))
    assert {by_k[k][i].mission_ns for k in range(102, 150) for i in (1, 3, 4)} == {125 * P}


def test_a_ground_hold_does_not_coast():
    c = FleetClock(1, T0, P, MARGIN, setpoint_loss_ns=25 * P)
    view = c.step(T0 + 10 * P, "ground hold")
    assert view.paused and not view.coasting(T0 + 10 * P) and view.mission_ns == 10 * P


def test_a_paused_message_of_an_older_pause_does_not_move_the_next_one():
    """Agent 1's last word from agent 3 is a paused message of the first pause (3 fell silent to
    it before announcing the resume): the second pause still stands where it began."""
    clocks, inbox = _fleet(3), {}
    def cut(src, dst, k):
        return not (src == 3 and dst == 1 and k > 52)
    for k in range(0, 120):
        _tick(clocks, k, {1: "ground hold"} if 20 <= k < 50 else {}, deliver=cut, inbox=inbox)
    last3 = clocks[1].others[3]
    assert last3.paused and last3.frozen_ns == 20 * P and clocks[1].anchor_ns > T0 + 52 * P
    running = clocks[1].running_mission_ns(T0 + 120 * P)
    view = clocks[1].step(T0 + 120 * P, "ground hold")
    assert view.paused and view.mission_ns == running > 20 * P
