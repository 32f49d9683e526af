"""`swarm security zenoh|mavlink DIR ...`: write a fleet's security material.

    swarm security zenoh DIR --fleet F --agents N [--endpoint tcp/HOST:7447] [--listen EP] [--tls]
    swarm security mavlink DIR --vehicles N

`zenoh`: the router config with the access control list, the user dictionary and one client
config per identity (swarm.net.security.write_secure_configs); `mavlink`: one MAVLink 2
signing key per vehicle (swarm.mavlink.signing.make_keys: vehicle_<i>.key, mode 0600).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.mavlink.signing import make_keys
from swarm.net.security import write_secure_configs

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm security", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    z = sub.add_parser("zenoh", help="router config + user dictionary + one client config each")
    z.add_argument("directory", type=Path)
    z.add_argument("--fleet", required=True)
    z.add_argument("--agents", type=int, required=True)
    z.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="where clients connect")
    z.add_argument("--listen", default=None, help="where the router listens (default --endpoint)")
    z.add_argument("--tls", action="store_true", help="TLS (endpoint tls/host:port)")
    z.add_argument(
        "--relative-to", type=Path, default=None, help="write paths relative to this directory"
    )
    k = sub.add_parser("mavlink", help="one signing key per vehicle")
    k.add_argument("directory", type=Path)
    k.add_argument("--vehicles", type=int, required=True)
    return parser


def main(argv: list[str]) -> int:
    """Write the material; a SwarmError (bad fleet, no openssl, ...) ends `swarm` with 1."""
    args = build_parser().parse_args(argv)
    if args.what == "zenoh":
        paths = write_secure_configs(
            args.directory, args.fleet, args.agents, args.endpoint, args.tls,
            listen_endpoint=args.listen, relative_to=args.relative_to,
        )
        for name, path in paths.items():
            print(f"{name:<10} {path}")
    else:
        for path in make_keys(args.directory, args.vehicles):
            print(path)
    return 0
