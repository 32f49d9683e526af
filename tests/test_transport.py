"""Transport with real Zenoh sessions in separate processes."""

from __future__ import annotations

import os
import signal
import time

import msgspec
import pytest
from support import PY, REPO, free_port_base, new_fleet, wait_for

from swarm.errors import NoAgentError, TransportError
from swarm.messages import AgentConfig, AgentState, CommandAck, FleetCommand, encode
from swarm.net import keys, transport
from swarm.net import session as session_module

PEER = [PY, str(REPO / "tests" / "peer_tool.py")]


@pytest.fixture
def session():
    with transport.open_session() as s:
        yield s


def _states(session, fleet):
    counter = transport.DropCounter()
    return transport.LatestCache(session, keys.all_agent_states(fleet), AgentState, counter), counter


def test_keys_are_built_in_one_place():
    assert keys.agent_state("f1", 3) == "swarm/f1/agent/3/state"
    assert keys.parse_agent_id("swarm/f1/agent/12/control") == 12
    assert keys.parse_alive("swarm/f1/alive/agent/4") == ("agent", "4")
    with pytest.raises(TransportError, match="fleet name"):
        keys.fleet_root("bad/fleet")


def test_zenoh_options_round_trip_through_argv():
    import argparse

    parser = argparse.ArgumentParser()
    transport.add_zenoh_args(parser)
    opts = transport.ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7999",), scouting=False)
    again = transport.ZenohOptions.from_args(parser.parse_args(opts.to_argv()))
    assert again == opts
    conf = transport.zenoh_config(transport.ZenohOptions())
    assert '"lo"' in conf.get_json("scouting/multicast/interface")
    assert "127.0.0.1" in conf.get_json("listen/endpoints")


def test_bad_zenoh_config_file_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(TransportError, match="bad.json5"):
        transport.zenoh_config(transport.ZenohOptions(config_file=str(bad)))


@pytest.mark.slow
def test_state_from_another_process_arrives(session, fleet, procs):
    cache, counter = _states(session, fleet)
    procs.start("peer", PEER + [fleet, "7"])
    latest = wait_for(lambda: cache.poll().get(7), 20, "agent 7 state")
    msg, recv_ns = latest
    assert msg.agent_id == 7 and msg.lat_deg == 52.0
    first_seq = msg.seq
    wait_for(lambda: cache.poll()[7][0].seq >= first_seq + 10, 10, "ten more states")
    assert counter.total == 0


def test_query_to_absent_agent_returns_at_once(session, fleet):
    cfg = AgentConfig(fleet=fleet, agent_id=9, config_id=1, dims=2, edges=[], gain=1.0)
    t0 = time.monotonic()
    with pytest.raises(NoAgentError, match="no agent 9"):
        transport.upload_config(session, fleet, cfg, timeout_s=5.0)
    assert time.monotonic() - t0 < 1.0


@pytest.mark.slow
def test_liveliness_sees_sigkill_fast_and_sigstop_within_lease(session, fleet, procs):
    watcher = transport.LivelinessWatcher(session, fleet, "agent")
    victim = procs.start("kill", PEER + [fleet, "1"])
    wait_for(lambda: "1" in watcher.alive(), 20, "agent 1 alive")
    watcher.events()
    victim.signal(signal.SIGKILL)
    killed_ns = time.time_ns()
    wait_for(lambda: "1" not in watcher.alive(), 5, "agent 1 gone after SIGKILL", poll_s=0.001)
    gone = [ns for ident, up, ns in watcher.events() if ident == "1" and not up]
    kill_ms = (gone[0] - killed_ns) / 1e6
    assert kill_ms < 100, f"SIGKILL seen after {kill_ms:.1f} ms"

    hung = procs.start("hang", PEER + [fleet, "2"])
    wait_for(lambda: "2" in watcher.alive(), 20, "agent 2 alive")
    watcher.events()
    hung.signal(signal.SIGSTOP)
    stopped_ns = time.time_ns()
    try:
        wait_for(lambda: "2" not in watcher.alive(), 5, "agent 2 gone after SIGSTOP", poll_s=0.005)
        gone = [ns for ident, up, ns in watcher.events() if ident == "2" and not up]
        stop_s = (gone[0] - stopped_ns) / 1e9
        assert stop_s < 1.5, f"SIGSTOP seen after {stop_s:.2f} s"
    finally:
        hung.signal(signal.SIGCONT)


@pytest.mark.slow
def test_two_fleets_do_not_see_each_other(session, procs):
    fleet_a, fleet_b = new_fleet("a"), new_fleet("b")
    cache_a, _ = _states(session, fleet_a)
    procs.start("a", PEER + [fleet_a, "1"])
    procs.start("b", PEER + [fleet_b, "2"])
    wait_for(lambda: cache_a.poll().get(1), 20, "fleet a's agent")
    time.sleep(0.5)
    assert set(cache_a.poll()) == {1}


@pytest.mark.slow
def test_a_scouting_group_keeps_peers_apart(session, procs):
    """A peer that scouts in another multicast group ($SWARM_ZENOH_SCOUTING) is not found, one in
    ours is: experiments on one machine, or the lanes of `make test`, stay apart."""
    ours = session_module.scouting_group()
    host, _, port = ours.rpartition(":")
    other = f"{host}:{int(port) + 1000}"
    fleet = new_fleet("grp")
    cache, _ = _states(session, fleet)
    apart = procs.start("other", PEER + [fleet, "2"], env={session_module.SCOUTING_ENV: other})
    procs.start("ours", PEER + [fleet, "1"], env={session_module.SCOUTING_ENV: ours})
    wait_for(lambda: cache.poll().get(1), 20, "the agent in our group")
    time.sleep(1.0)
    assert set(cache.poll()) == {1}, f"ours {ours}, other {other}: {sorted(cache.poll())}"
    assert apart.alive(), procs.log("other")[-2000:]  # publishing all along, in its own group


@pytest.mark.parametrize("value", ["7450", "10.0.0.1:7450", "224.0.0.224:0", "224.0.0.224:x", "lo:7450"])
def test_a_bad_scouting_group_is_refused_naming_the_variable(value, monkeypatch):
    monkeypatch.setenv(session_module.SCOUTING_ENV, value)
    with pytest.raises(TransportError, match=f"SWARM_ZENOH_SCOUTING={value!r}"):
        session_module.scouting_group()


def test_the_scouting_group_defaults_to_zenohs(monkeypatch):
    monkeypatch.delenv(session_module.SCOUTING_ENV, raising=False)
    assert session_module.scouting_group() == "224.0.0.224:7446"
    monkeypatch.setenv(session_module.SCOUTING_ENV, " 224.0.0.225:7460 ")
    assert session_module.scouting_group() == "224.0.0.225:7460"
    assert os.environ[session_module.SCOUTING_ENV].strip() == "224.0.0.225:7460"


@pytest.mark.slow
def test_clients_reach_each_other_through_swarm_router(procs):
    port = free_port_base(1)
    endpoint = f"tcp/127.0.0.1:{port}"
    procs.start("router", [PY, "-m", "swarm", "router", "--listen", endpoint, "--no-scouting"])
    fleet = new_fleet("r")
    client = ["--zenoh-mode", "client", "--connect", endpoint, "--no-scouting"]
    opts = transport.ZenohOptions(mode="client", connect=(endpoint,), scouting=False)

    def open_client():
        try:
            return transport.open_session(opts)
        except TransportError:
            return None

    session = wait_for(open_client, 20, "router accepting clients", poll_s=0.2)
    try:
        cache, _ = _states(session, fleet)
        procs.start("peer", PEER + [fleet, "3"] + client)
        wait_for(lambda: cache.poll().get(3), 20, "state through the router")
    finally:
        session.close()


def test_malformed_payloads_are_counted_and_dropped(session, fleet):
    counter = transport.DropCounter()
    cache = transport.LatestCache(session, keys.all_agent_states(fleet), AgentState, counter)
    inbox = transport.Inbox(session, keys.fleet_cmd(fleet), FleetCommand, counter)
    listener = transport.CommandListener(session, fleet, 1, counter)
    watcher_counter = transport.DropCounter()
    acks = transport.Inbox(session, keys.all_agent_acks(fleet), CommandAck, watcher_counter)
    good = AgentState(
        agent_id=2, seq=1, stamp_ns=1, lat_deg=0, lon_deg=0, alt_m=0,
        velocity_ned_m_s=[0, 0, 0], yaw_rad=0,
    )
    garbage = [b"", b"\xff\xfe", b"{", b'{"agent_id": "x"}', b"[]", b"null", b"1e999"]
    with transport.open_session() as other:
        # A fresh session's first puts go nowhere until it has discovered our subscribers.
        probe = msgspec.structs.replace(good, agent_id=4, stamp_ns=0)
        wait_for(
            lambda: other.put(keys.agent_state(fleet, 4), encode(probe)) or cache.poll().get(4),
            20, "the sending session connected", poll_s=0.1,
        )
        cache.forget(4)
        for payload in garbage:
            other.put(keys.agent_state(fleet, 2), payload)
            other.put(keys.fleet_cmd(fleet), payload)
            other.put(keys.agent_ack(fleet, 1), payload)
        # a state claiming to be agent 2 on agent 3's key is refused too, and so is a state
        # stamped in the future (it would pin the cache and steer extrapolation)
        other.put(keys.agent_state(fleet, 3), encode(good))
        future = msgspec.structs.replace(good, stamp_ns=time.time_ns() + 10**12)
        other.put(keys.agent_state(fleet, 2), encode(future))
        other.put(keys.agent_state(fleet, 2), encode(good))
        wait_for(lambda: cache.poll().get(2), 5, "the good state after the garbage")
    n = len(garbage)
    # Inboxes decode (and count) when drained; the garbage drains to nothing.
    inbox_msgs: list = []

    def commands_counted() -> bool:
        inbox_msgs.extend(inbox.drain() + listener.drain())
        return counter.counts.get("FleetCommand", 0) >= 2 * n

    def acks_counted() -> bool:
        inbox_msgs.extend(acks.drain())
        return watcher_counter.total >= n

    wait_for(commands_counted, 5, "commands counted")
    wait_for(acks_counted, 5, "acks counted")
    assert inbox_msgs == []
    assert counter.counts["AgentState"] == n + 2
    assert set(cache.poll()) - {4} == {2}  # 4: a late copy of the connection probe
    assert inbox.drain() == [] and listener.drain() == [] and acks.drain() == []


def test_command_broadcast_collects_acks_and_retries(session, fleet):
    counter = transport.DropCounter()
    with transport.open_session() as agent_side:
        listeners = {i: transport.CommandListener(agent_side, fleet, i, counter) for i in (1, 2)}
        import threading

        stop = threading.Event()

        def serve():
            while not stop.is_set():
                for i, lst in listeners.items():
                    for cmd in lst.drain():
                        lst.ack(cmd, ok=(i == 1), reason="" if i == 1 else "not ready")
                time.sleep(0.005)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        try:
            cmd = FleetCommand(cmd_id="c1", kind="hold", issued_ns=time.time_ns())
            acks = transport.send_command(session, fleet, cmd, expect={1, 2, 3}, timeout_s=1.5)
        finally:
            stop.set()
            thread.join()
    assert acks[1].ok and not acks[2].ok and acks[2].reason == "not ready"
    assert 3 not in acks


def test_wait_alive_returns_on_the_tokens_and_names_the_missing(session, fleet):
    token = transport.declare_alive(session, fleet, "agent", 1)
    try:
        transport.wait_alive(session, fleet, "agent", {"1"}, 5.0)
        with pytest.raises(TransportError, match=r"agent: 1 not alive after 0.3 s \(1 up; missing 2\)"):
            transport.wait_alive(session, fleet, "agent", {"1", "2"}, 0.3)

        def dead() -> None:
            raise RuntimeError("child exited")

        with pytest.raises(RuntimeError, match="child exited"):
            transport.wait_alive(session, fleet, "agent", {"1", "2"}, 5.0, dead)
    finally:
        token.undeclare()
