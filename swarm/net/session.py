"""Zenoh sessions: how a process joins the network, built in one place.

`zenoh_config` is the one place a Zenoh Config is built. Default: peer mode, multicast
scouting on the loopback interface only and listening on 127.0.0.1, so every Zenoh program on
the machine finds the fleet and nothing leaks onto the LAN. Multi-host runs use client mode
and `--connect` to a router (`swarm router`). `add_zenoh_args` gives every executable the same
flags and `ZenohOptions.from_args` reads them; `open_session` opens a session (a context
manager). swarm.net.transport re-exports all four.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from typing import Any

import zenoh

from swarm.errors import TransportError

__all__ = ["ZenohOptions", "add_zenoh_args", "zenoh_config", "open_session"]

# The router runs on Zenoh's defaults (lease 10 s, wait_before_close 5 s). The whole-suite router
# stall after a client was blackholed (2.5-10 s) was not these settings (a 2 s or 5 s lease, a 1 s
# wait_before_close and 4 TX threads were tried on 2026-12-20 and changed nothing): the suite's
# routers ran on the agent's one-worker ZENOH_RUNTIME, leaked into pytest's environment
# (agent_proc.AGENT_ENVIRONMENT says why the agent's TX now has its own worker).

# Machine-local discovery: multicast scouting on loopback. The group is Zenoh's default.
_MULTICAST_ADDRESS = "224.0.0.224:7446"


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the Zenoh network. Build with from_args; pass on with to_argv."""

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    scouting: bool = True
    lease_ms: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ZenohOptions:
        return cls(
            mode=args.zenoh_mode,
            connect=tuple(args.connect or ()),
            listen=tuple(args.listen or ()),
            config_file=args.zenoh_config or os.environ.get("ZENOH_CONFIG") or None,
            scouting=not args.no_scouting,
        )

    def to_argv(self) -> list[str]:
        argv = ["--zenoh-mode", self.mode]
        for ep in self.connect:
            argv += ["--connect", ep]
        for ep in self.listen:
            argv += ["--listen", ep]
        if self.config_file:
            argv += ["--zenoh-config", self.config_file]
        if not self.scouting:
            argv.append("--no-scouting")
        return argv


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The shared Zenoh flags of every executable."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-mode", choices=("peer", "client", "router"), default="peer")
    g.add_argument("--connect", action="append", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    g.add_argument("--listen", action="append", metavar="ENDPOINT")
    g.add_argument(
        "--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (default: $ZENOH_CONFIG)"
    )
    g.add_argument(
        "--no-scouting", action="store_true", help="disable multicast discovery (use --connect)"
    )


def zenoh_config(opts: ZenohOptions, *, lease_ms: int | None = None) -> zenoh.Config:
    """The one place every Zenoh Config of the project is built."""
    if opts.config_file:
        try:
            conf = zenoh.Config.from_file(opts.config_file)
        except Exception as exc:  # zenoh raises its own ZError with the parse message
            raise TransportError(f"zenoh config {opts.config_file}: {exc}") from None
    else:
        conf = zenoh.Config()
    if not opts.config_file or opts.mode != "peer":
        conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    elif not opts.config_file and opts.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if not opts.config_file:
        multicast = opts.scouting and opts.mode != "client"
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
        if multicast:
            conf.insert_json5("scouting/multicast/interface", json.dumps("lo"))
            conf.insert_json5("scouting/multicast/address", json.dumps(_MULTICAST_ADDRESS))
        # Routers and clients gossip; peers on loopback find each other by multicast.
        conf.insert_json5("scouting/gossip/enabled", json.dumps(True))
        # States are express (one batch each): with the default 2-batch queue a process that
        # is briefly starved of CPU drops them. A deeper queue absorbs a scheduling hiccup;
        # drop-on-congestion still bounds the latency.
        for prio in ("interactive_high", "data_high"):
            conf.insert_json5(f"transport/link/tx/queue/size/{prio}", json.dumps(16))
    lease = lease_ms if lease_ms is not None else opts.lease_ms
    if lease is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease)))
        conf.insert_json5("transport/link/tx/keep_alive", json.dumps(4))
    for key, value in opts.extra.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


_log_ready = False


def _init_zenoh_log() -> None:
    """Zenoh's own log, once per process, when RUST_LOG asks for it (e.g. RUST_LOG=error: a
    transport closed for a peer that stopped reading; zenoh=debug: leases, links, closes).
    Zenoh writes it to stdout, where some commands print their results: off by default."""
    global _log_ready
    if not _log_ready and os.environ.get("RUST_LOG"):
        _log_ready = True
        zenoh.init_log_from_env_or("error")


def open_session(opts: ZenohOptions | None = None, *, lease_ms: int | None = None) -> zenoh.Session:
    """Open a session (use as a context manager so it is closed)."""
    opts = opts or ZenohOptions()
    _init_zenoh_log()
    try:
        return zenoh.open(zenoh_config(opts, lease_ms=lease_ms))
    except TransportError:
        raise
    except Exception as exc:
        raise TransportError(f"cannot open a zenoh session ({opts.mode}): {exc}") from None
