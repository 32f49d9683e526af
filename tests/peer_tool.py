"""A small real Zenoh process for transport tests: publishes states, holds a liveliness token.

    python tests/peer_tool.py FLEET AGENT_ID [--rate 50] [--count N] [zenoh args]
Prints "ready" once its session is open.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.messages import AgentState  # noqa: E402
from swarm.net import keys, transport  # noqa: E402


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("fleet")
    parser.add_argument("agent_id", type=int)
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--count", type=int, default=0, help="0 = until killed")
    transport.add_zenoh_args(parser)
    args = parser.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    opts = transport.ZenohOptions.from_args(args)
    with transport.open_session(opts, lease_ms=transport.AGENT_LEASE_MS) as session:
        token = transport.declare_alive(session, args.fleet, "agent", args.agent_id)
        pub = transport.StatePublisher(session, keys.agent_state(args.fleet, args.agent_id))
        print("ready", flush=True)
        seq = 0
        while not stop.is_set() and (args.count == 0 or seq < args.count):
            pub.put(
                AgentState(
                    agent_id=args.agent_id,
                    seq=seq,
                    stamp_ns=time.time_ns(),
                    lat_deg=52.0,
                    lon_deg=6.0,
                    alt_m=10.0,
                    velocity_ned_m_s=[0.0, 0.0, 0.0],
                    yaw_rad=0.0,
                )
            )
            seq += 1
            stop.wait(1.0 / args.rate)
        token.undeclare()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
