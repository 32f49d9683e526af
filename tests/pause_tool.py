"""A ground hold on the lockstep schedule, for tests/test_pause.py (its own process: the test
process never opens a Zenoh session, so it may fork).

    python tests/pause_tool.py --fleet F --agents 4 --hold-at 6 --resume-at 7

Waits for the mission's start command on swarm/<fleet>/cmd, then sends `hold` scheduled at
t0 + hold_at and `resume` at t0 + resume_at (FleetCommand.at_ns: sim time), each acked by
every agent, prints PAUSE_TOOL_DONE t0=... and exits.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from swarm.messages import FleetCommand  # noqa: E402
from swarm.net import keys, transport  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--hold-at", type=float, required=True)
    parser.add_argument("--resume-at", type=float, required=True)
    parser.add_argument("--timeout", type=float, default=300.0)
    args = parser.parse_args()
    counter = transport.DropCounter()
    session = transport.open_session(transport.ZenohOptions())
    try:
        with transport.Inbox(session, keys.fleet_cmd(args.fleet), FleetCommand, counter) as inbox:
            print("PAUSE_TOOL_READY", flush=True)
            deadline = time.monotonic() + args.timeout
            t0 = None
            while t0 is None and time.monotonic() < deadline:
                inbox.wait(0.05)
                for _key, cmd in inbox.drain():
                    if cmd.kind == "start" and cmd.t0_ns is not None:
                        t0 = cmd.t0_ns
            if t0 is None:
                print("PAUSE_TOOL_NO_START", flush=True)
                return 1
        agents = range(1, args.agents + 1)
        for kind, at_s in (("hold", args.hold_at), ("resume", args.resume_at)):
            cmd = FleetCommand(
                cmd_id=f"{kind}-{uuid.uuid4().hex[:12]}", kind=kind, issued_ns=time.time_ns(),  # type: ignore[arg-type]
                at_ns=t0 + int(round(at_s * 1e9)),
            )
            acks = transport.send_command(session, args.fleet, cmd, agents, timeout_s=10.0, retries=4)
            print(f"PAUSE_TOOL {kind} acked by {sorted(acks)}", flush=True)
        print(f"PAUSE_TOOL_DONE t0={t0}", flush=True)
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
