"""`swarm record --fleet F --out FILE`: everything on swarm/<fleet>/** into an MCAP file.

The front-end of swarm.recording.recorder.Recorder: parses the options, opens the session,
records until SIGINT/SIGTERM (or --duration), prints the summary. An existing --out is never
clobbered (a restarted recorder writes run.1.mcap, run.2.mcap, ...).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

from swarm.errors import RecordingError
from swarm.net import keys
from swarm.net.transport import ZenohOptions, add_zenoh_args, open_session
from swarm.recording.recorder import Recorder

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """`swarm record --fleet F --out FILE [--scenario TOML] [zenoh args]`."""
    parser = argparse.ArgumentParser(prog="swarm record", description=__doc__.split("\n")[0])
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--out", required=True, type=Path, help="MCAP file (never overwritten)")
    parser.add_argument("--scenario", type=Path, help="scenario TOML to store as metadata")
    parser.add_argument(
        "--viz-rate", type=float, default=10.0, help="Foxglove extras per second (0: none)"
    )
    parser.add_argument("--chunk-flush", type=float, default=1.0, help="max seconds per chunk")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--handler",
        choices=("fifo", "callback"),
        default="callback",
        help="a Python callback that only enqueues (default), or Zenoh's FIFO + a receive thread",
    )
    parser.add_argument(
        "--lockstep", action="store_true",
        help="the plant runs lockstep sim time: log_time = sim time, publish_time = wall receive time",
    )
    add_zenoh_args(parser)
    return parser


def main(argv: list[str]) -> int:
    """`swarm record --fleet F --out FILE [--scenario TOML] [zenoh args]`."""
    args = build_parser().parse_args(argv)
    keys.validate_fleet(args.fleet)
    toml_text = None
    if args.scenario is not None:
        try:
            toml_text = args.scenario.read_text()
        except OSError as exc:
            raise RecordingError(f"--scenario {args.scenario}: {exc}") from None

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    opts = ZenohOptions.from_args(args)
    with open_session(opts) as session:
        recorder = Recorder(
            session,
            args.fleet,
            args.out,
            scenario_toml=toml_text,
            scenario_path=str(args.scenario) if args.scenario else None,
            viz_rate_hz=args.viz_rate,
            chunk_flush_s=args.chunk_flush,
            handler=args.handler,
            lockstep=args.lockstep,
        )
        path = recorder.start()
        print(f"recording {keys.fleet_all(args.fleet)} -> {path}", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and not recorder.failed.is_set():
            left = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if left <= 0:
                break
            stop.wait(left)
        summary = recorder.stop()
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2), flush=True)
    else:
        print(summary.text(), flush=True)
    if summary.error:
        print(f"swarm record: {summary.error}", file=sys.stderr)
        return 1
    return 0
