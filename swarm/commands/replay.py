"""`swarm replay FILE [--speed X] [--topics ...] [--fleet NEW] [--verify] [--view [PORT]]`.

The front-end of swarm.recording.replay: republish a recording onto Zenoh at its original
timing (divided by --speed), or --verify it by re-simulating every recorded control tick, or
(--view) stream it to a Foxglove WebSocket server instead of Zenoh (swarm.recording.live).
"""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path

from swarm.errors import RecordingError
from swarm.net.transport import ZenohOptions, add_zenoh_args, open_session
from swarm.recording.replay import replay, verify

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm replay",
        description="A recorded run back onto Zenoh, or (--verify) re-simulated offline.",
    )
    parser.add_argument("file", type=Path)
    parser.add_argument("--speed", type=float, default=1.0, help="time scale (10 = 10x faster)")
    parser.add_argument(
        "--topics", nargs="+", metavar="KEYEXPR", help="only these topics ('*', '**' allowed)"
    )
    parser.add_argument("--fleet", help="republish under this fleet name")
    parser.add_argument("--include-viz", action="store_true", help="also the viz/ channels")
    parser.add_argument(
        "--wait", type=float, default=3.0, help="seconds to wait for a subscriber first"
    )
    parser.add_argument("--verify", action="store_true", help="re-simulate the control ticks")
    parser.add_argument(
        "--view",
        nargs="?",
        type=int,
        const=8765,
        metavar="PORT",
        help="stream to a Foxglove WebSocket server on PORT (default 8765) instead of Zenoh",
    )
    parser.add_argument("--host", default="127.0.0.1", help="--view: address to serve on")
    parser.add_argument(
        "--linger",
        type=float,
        default=2.0,
        help="--view: keep serving this long after the end (the viewers' queues drain)",
    )
    parser.add_argument("--tolerance", type=float, default=1e-9, help="--verify: m/s")
    parser.add_argument(
        "--max-missing",
        type=float,
        default=0.0,
        metavar="RATIO",
        help="--verify: accept this fraction of ticks whose inputs were not recorded",
    )
    add_zenoh_args(parser)
    return parser


def main(argv: list[str]) -> int:
    """`swarm replay FILE [--speed X] [--topics ...] [--fleet NEW] [--verify]`"""
    args = build_parser().parse_args(argv)
    if not args.file.exists():
        raise RecordingError(f"{args.file}: no such file")
    if args.verify:
        result = verify(args.file, args.tolerance, max_missing_ratio=args.max_missing)
        print(result.text(), flush=True)
        return 0 if result.ok else 1
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if args.view is not None:
        return _view(args, stop)
    with open_session(ZenohOptions.from_args(args)) as session:
        res = replay(
            session,
            args.file,
            speed=args.speed,
            topics=args.topics,
            fleet=args.fleet,
            include_viz=args.include_viz,
            wait_s=args.wait,
            stop=stop,
        )
    print(
        f"replayed {res.published} messages on {res.topics} topics: {res.span_s:.2f} s of"
        f" recording in {res.wall_s:.2f} s (max lag {res.max_lag_s * 1e3:.1f} ms"
        f"{'' if res.matched else ', no subscriber matched'})",
        flush=True,
    )
    return 0


def _view(args: argparse.Namespace, stop: threading.Event) -> int:
    from swarm.recording.live import LiveServer, log_formats, stream_log

    name = f"swarm replay {args.file.name}"
    # A backlog deep enough that a viewer slower than --speed lags instead of losing messages.
    with LiveServer(
        host=args.host,
        port=args.view,
        name=name,
        time_capability=True,
        backlog=100_000,
        channels=log_formats(args.file),
    ) as server:
        print(f"swarm replay: {args.file} on {server.url}", flush=True)
        # --wait: how long to wait for a viewer subscribed to every channel before streaming
        res = stream_log(server, args.file, speed=args.speed, stop=stop, wait_s=args.wait)
        print(
            f"streamed {res.published} messages: {res.span_s:.2f} s of recording in"
            f" {res.wall_s:.2f} s{' (truncated file)' if res.truncated else ''}",
            flush=True,
        )
        if args.linger > 0:
            stop.wait(args.linger)  # a late viewer still gets the last message of each channel
    return 0
