"""One client of the router-stall reproduction (tests/router_stall.py), run inside a namespace.

    python tests/stall_peer.py FLEET ID OUT [--state-hz 50] [--status-hz 5] [--commander]
                               [--status-qos product|block] [zenoh args]

Like an agent on the wire, without a vehicle: a liveliness token and a watcher of the agents'
tokens; states (StatePublisher) at --state-hz; a status (the agents' own status publisher, or a
BlockingPublisher with --status-qos block) at --status-hz; subscribers to every agent's
state and status and to the fleet's commands, acknowledged as agents do. With --commander it
publishes no state: it sends a fleet command (send_command, as the ground station) every
0.5 s to the agents alive and counts the acks.

Prints "ready" once declared. On SIGTERM writes OUT (JSON): receive times of the states and
statuses by source, every put slower than 50 ms, the longest loop period, and the commands'
acks (commander), then exits 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.messages import AgentState, AgentStatus, FleetCommand  # noqa: E402
from swarm.net import keys, transport  # noqa: E402

SLOW_PUT_S = 0.05


def _status_publisher(session, fleet: str, ident: int, qos: str):
    key = keys.agent_status(fleet, ident)
    if qos == "block":
        return transport.BlockingPublisher(session, key)
    # What the agents publish their status with.
    return getattr(transport, "StatusPublisher", transport.ReliablePublisher)(session, key)


def _commander(session, fleet: str, watcher, stop: threading.Event, log: list[dict]) -> None:
    n = 0
    while not stop.wait(0.5):
        expect = {int(i) for i in watcher.alive()}
        if not expect:
            continue
        n += 1
        cmd = FleetCommand(cmd_id=f"c{n}-{uuid.uuid4().hex[:6]}", kind="hold", issued_ns=time.time_ns())
        sent = time.monotonic()
        acks = transport.send_command(session, fleet, cmd, expect, timeout_s=1.5)
        log.append(
            {
                "t_ns": cmd.issued_ns,
                "expect": sorted(expect),
                "acked": sorted(acks),
                "s": round(time.monotonic() - sent, 4),
            }
        )


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="stall_peer.py")
    parser.add_argument("fleet")
    parser.add_argument("ident", type=int)
    parser.add_argument("out", type=Path)
    parser.add_argument("--state-hz", type=float, default=50.0)
    parser.add_argument("--status-hz", type=float, default=5.0)
    parser.add_argument("--status-qos", choices=("product", "block"), default="product")
    parser.add_argument("--status-bytes", type=int, default=0, help="padding of each status")
    parser.add_argument("--commander", action="store_true")
    transport.add_zenoh_args(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    fleet, me = args.fleet, args.ident
    recv: dict[str, dict[int, list[int]]] = {"state": {}, "status": {}}
    slow_puts: list[dict] = []
    commands: list[dict] = []
    max_period_s = 0.0
    alive_events: list[tuple[str, bool, int]] = []
    opts = transport.ZenohOptions.from_args(args)
    with transport.open_session(opts, lease_ms=transport.AGENT_LEASE_MS) as session:
        watcher = transport.LivelinessWatcher(session, fleet, "agent")
        subs = {
            "state": transport.RawSubscriber(session, keys.all_agent_states(fleet)),
            "status": transport.RawSubscriber(session, keys.all_agent_status(fleet)),
        }
        worker = None
        if args.commander:
            worker = threading.Thread(
                target=_commander, args=(session, fleet, watcher, stop, commands), daemon=True
            )
            _token = None
            state_pub = status_pub = listener = None
        else:
            _token = transport.declare_alive(session, fleet, "agent", me)
            state_pub = transport.StatePublisher(session, keys.agent_state(fleet, me))
            status_pub = _status_publisher(session, fleet, me, args.status_qos)
            listener = transport.CommandListener(session, fleet, me, transport.DropCounter())
        print("ready", flush=True)
        if worker is not None:
            worker.start()
        period = 1.0 / args.state_hz
        status_every = max(1, round(args.state_hz / args.status_hz))
        seq = 0
        last = time.monotonic()
        while not stop.is_set():
            now_ns = time.time_ns()
            for kind, sub in subs.items():
                while (got := sub.try_recv()) is not None:
                    src = keys.parse_agent_id(got[0])
                    if src is not None:
                        recv[kind].setdefault(src, []).append(now_ns)
            if not args.commander:
                alive_events += watcher.events()
            if state_pub is not None:
                puts = [("state", state_pub, AgentState(
                    agent_id=me, seq=seq, stamp_ns=now_ns, lat_deg=52.0, lon_deg=6.0, alt_m=10.0,
                    velocity_ned_m_s=[0.0, 0.0, 0.0], yaw_rad=0.0,
                ))]
                if seq % status_every == 0:
                    puts.append(("status", status_pub, AgentStatus(
                        agent_id=me, stamp_ns=now_ns, state="running", last_error="x" * args.status_bytes
                    )))
                for kind, pub, msg in puts:
                    t = time.monotonic()
                    pub.put(msg)
                    took = time.monotonic() - t
                    if took > SLOW_PUT_S:
                        slow_puts.append({"kind": kind, "t_ns": now_ns, "s": round(took, 4)})
                for cmd in listener.drain():
                    listener.ack(cmd, True)
            seq += 1
            stop.wait(period)
            t = time.monotonic()
            max_period_s = max(max_period_s, t - last)
            last = t
        result = {
            "ident": me,
            "recv": {kind: {str(k): v for k, v in by.items()} for kind, by in recv.items()},
            "slow_puts": slow_puts,
            "max_period_s": round(max_period_s, 4),
            "commands": commands,
            "alive_events": alive_events,
        }
        args.out.write_text(json.dumps(result))
        closing = time.monotonic()
    print(f"closed in {time.monotonic() - closing:.3f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
