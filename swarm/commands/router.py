"""`swarm router [--listen ENDPOINT] [--connect ENDPOINT] [--zenoh-config FILE]`: a Zenoh router for multi-host runs.

A Python session in router mode (no zenohd needed): the fleet's clients `--connect` to it, and
`--connect` (repeatable) joins it to the routers of other hosts (one router per host).
With --zenoh-config (e.g. the ACL config of swarm.net.security) the file keeps its own
endpoints unless --listen is given; otherwise it listens on tcp/0.0.0.0:7447.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading

from swarm.net.transport import ZenohOptions, open_session

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm router", description=__doc__.split("\n")[0])
    parser.add_argument(
        "--listen", action="append", default=None, help="endpoint (default tcp/0.0.0.0:7447)"
    )
    parser.add_argument(
        "--connect", action="append", default=None, metavar="ENDPOINT",
        help="another host's router, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    parser.add_argument("--zenoh-config", metavar="FILE", default=os.environ.get("ZENOH_CONFIG"))
    parser.add_argument("--no-scouting", action="store_true")
    return parser


def main(argv: list[str]) -> int:
    """`swarm router`: a Zenoh router (a Python session in router mode) for multi-host runs."""
    args = build_parser().parse_args(argv)
    # A config file keeps its own endpoints unless --listen is given.
    default_listen = [] if args.zenoh_config else ["tcp/0.0.0.0:7447"]
    opts = ZenohOptions(
        mode="router",
        listen=tuple(args.listen or default_listen),
        connect=tuple(args.connect or ()),
        config_file=args.zenoh_config,
        scouting=not args.no_scouting,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with open_session(opts) as session:
        where = ", ".join(opts.listen) or f"the endpoints of {opts.config_file}"
        print(f"swarm router {session.zid()} listening on {where}", flush=True)
        stop.wait()
    return 0
