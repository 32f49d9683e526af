"""`swarm view --fleet F [--port 8765] [--host 127.0.0.1]`: watch a fleet live in Foxglove.

Subscribes to swarm/<fleet>/** and serves every channel, with the recording's schemas, and the
3D scene drawn from them (swarm.recording.live) on a Foxglove WebSocket server. Open Foxglove
(or Lichtblick), "Open connection", Foxglove WebSocket, ws://HOST:PORT; config/foxglove/
layout.json arranges the 3D, plot and state panels. Runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import threading
import time

from swarm.net import keys
from swarm.net.transport import (
    RawSubscriber,
    ZenohOptions,
    add_zenoh_args,
    declare_alive,
    open_session,
)
from swarm.recording.live import DEFAULT_PORT, LiveFeed, LiveServer
from swarm.recording.mcap_io import channel_format

__all__ = ["build_parser", "main"]

_STOP = object()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm view", description=__doc__.split("\n")[0])
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket port (0: any)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on")
    parser.add_argument(
        "--scene-rate", type=float, default=20.0, help="3D scene updates per second (0: none)"
    )
    add_zenoh_args(parser)
    return parser


def main(argv: list[str]) -> int:
    """`swarm view --fleet F [--port 8765] [--host 127.0.0.1] [zenoh args]`"""
    args = build_parser().parse_args(argv)
    fleet = keys.validate_fleet(args.fleet)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    samples: queue.SimpleQueue = queue.SimpleQueue()

    def on_put(key_expr: str, payload: bytes) -> None:
        # Only stamp and enqueue: never block inside the Zenoh runtime.
        samples.put((key_expr, payload, time.time_ns()))

    # The fleet-wide channels exist from the start (in every client's first advertisement);
    # the agents' appear with their first sample.
    fleet_keys = (
        keys.ground_design,
        keys.fleet_cmd,
        keys.plant_truth,
        keys.viz_scene,
        keys.viz_poses,
    )
    channels = {key(fleet): channel_format(key(fleet)) for key in fleet_keys}
    with LiveServer(
        host=args.host, port=args.port, name=f"swarm {fleet}", channels=channels
    ) as server:
        feed = LiveFeed(server, fleet, scene_hz=args.scene_rate)

        def pump() -> None:
            while True:
                item = samples.get()
                if item is _STOP:
                    return
                feed.feed(*item)

        worker = threading.Thread(target=pump, name="live-feed", daemon=True)
        worker.start()
        with open_session(ZenohOptions.from_args(args)) as session:
            sub = RawSubscriber(session, keys.fleet_all(fleet), on_put)
            token = declare_alive(session, fleet, "viewer", os.getpid())
            print(f"swarm view: {keys.fleet_all(fleet)} on {server.url}", flush=True)
            while not stop.wait(0.2):
                pass
            token.undeclare()
            sub.close()
        samples.put(_STOP)
        worker.join(5)
        print(f"swarm view: served {feed.samples} samples", flush=True)
    return 0
