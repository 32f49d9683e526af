"""`swarm-ground` / `python -m ground_station`: argument parsing and exit codes only."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ground_station.app import COMMANDS, EXIT_INTERRUPTED, SCENARIO_REQUIRED, GroundOptions, run
from ground_station.results import EXIT_CODES_HELP, EXIT_USAGE, exit_code_of
from ground_station.station import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S
from swarm.errors import SwarmError
from swarm.net import keys, transport

__all__ = ["main", "build_parser"]

_HELP = {
    "upload": "validate + design the scenario, publish the design, upload each agent its share",
    "takeoff": "arm, offboard, climb to altitude (agents report 'ready')",
    "start": "takeoff if needed, wait until all are ready, start with a common t0",
    "hold": "every agent holds position (a fleet pause: the mission clock stands)",
    "resume": "continue the mission after a hold, from where its clock stopped",
    "stop": "stop the mission (agents hover)",
    "land": "land every agent",
    "monitor": "live table of agents, edges and formation (plain lines when not a TTY)",
    "run": "upload, takeoff, start, monitor for the duration, stop",
    "phase": "upload a new mission phase (FILE) to a fleet in flight, acked before its switch",
}

_EPILOG = f"""
run = validate, upload (all agents must ack), takeoff, wait until every agent is ready, start
with a common t0 (now + --start-delay), monitor until the duration ends, stop. Agents that come
back after a crash are reconfigured and rejoin with the same t0 (--rejoin, default).
Ctrl-C / SIGTERM: `run` sends stop to the fleet first (once takeoff was sent) and exits 130;
`monitor` exits 0; other commands exit 130. The fleet never needs the ground station to fly.
hold/resume/stop/land/monitor without SCENARIO address every agent alive (by liveliness) and
take the mission t0 from the agents' status.

{EXIT_CODES_HELP}
  130 interrupted (SIGINT/SIGTERM)
"""


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fleet", required=True, help="fleet name (letters, digits, '_', '-')")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S",
        help="run: mission seconds (default: the scenario's duration_s); monitor: seconds to"
        " monitor (default: until interrupted)",
    )
    parser.add_argument(
        "--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
        help=f"per-request timeout for uploads and command acks (default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--retries", type=int, default=DEFAULT_RETRIES, metavar="N",
        help=f"retries of an unanswered upload or command (default {DEFAULT_RETRIES})",
    )
    parser.add_argument(
        "--rejoin", action=argparse.BooleanOptionalAction, default=True,
        help="reconfigure agents that come back and bring them into the mission (default on)",
    )
    parser.add_argument(
        "--wait-agents", type=float, default=10.0, metavar="S",
        help="how long to wait for the agents to be alive (default 10)",
    )
    parser.add_argument(
        "--ready-timeout", type=float, default=60.0, metavar="S",
        help="how long takeoff may take until every agent is ready (default 60)",
    )
    parser.add_argument(
        "--start-delay", type=float, default=1.0, metavar="S",
        help="t0 = now + S when starting, so every agent starts s(t) at 0 together (default 1)",
    )
    parser.add_argument("--land", action="store_true", help="run: land after the stop")
    parser.add_argument(
        "--lockstep", action="store_true",
        help="the plant runs lockstep sim time: read time on swarm/<fleet>/clock and send the whole"
        " schedule (start with t0 = now + a take-off budget) before sim time moves",
    )
    transport.add_zenoh_args(parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm-ground",
        description="Ground station: design, upload, fleet commands and live monitor.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        p = sub.add_parser(
            name, help=_HELP[name], description=_HELP[name], epilog=_EPILOG,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        if name == "phase":
            p.add_argument("phase_file", type=Path, metavar="FILE", help="the phase: at_s, morph_s, [motion], [scaling], [formation]")
            p.add_argument("--at", type=float, default=None, metavar="S", help="switch instant, mission seconds (default: at_s in FILE)")
            p.add_argument("--margin", type=float, default=1.0, metavar="S", help="refuse unless the switch is more than S ahead (default 1)")
            p.add_argument("--scenario", type=Path, default=None, help="the mission, when no ground station serves it")
        elif name in SCENARIO_REQUIRED:
            p.add_argument("scenario", type=Path, metavar="SCENARIO", help="scenario TOML file")
        else:
            p.add_argument(
                "scenario", type=Path, nargs="?", default=None, metavar="SCENARIO",
                help="optional scenario TOML (default: every agent alive in the fleet)",
            )
        _common(p)
    return parser


def _options(args: argparse.Namespace) -> GroundOptions:
    keys.validate_fleet(args.fleet)
    for name in ("timeout", "wait_agents", "ready_timeout"):
        if getattr(args, name) <= 0:
            raise argparse.ArgumentTypeError(f"--{name.replace('_', '-')} must be > 0")
    if args.duration is not None and args.duration <= 0:
        raise argparse.ArgumentTypeError("--duration must be > 0")
    if args.retries < 0 or args.start_delay < 0:
        raise argparse.ArgumentTypeError("--retries and --start-delay must be >= 0")
    return GroundOptions(
        command=args.command,
        fleet=args.fleet,
        scenario=args.scenario,
        duration_s=args.duration,
        timeout_s=args.timeout,
        retries=args.retries,
        rejoin=args.rejoin,
        wait_agents_s=args.wait_agents,
        ready_timeout_s=args.ready_timeout,
        start_delay_s=args.start_delay,
        land=args.land,
        zenoh=transport.ZenohOptions.from_args(args),
        lockstep=args.lockstep,
        phase_file=getattr(args, "phase_file", None),
        at_s=getattr(args, "at", None),
        margin_s=getattr(args, "margin", 1.0),
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of `swarm-ground`; returns the exit code (see --help)."""
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)  # exits 2 on bad usage
    try:
        opts = _options(args)
    except (argparse.ArgumentTypeError, SwarmError) as exc:
        print(f"swarm-ground: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return run(opts)
    except SwarmError as exc:
        print(f"swarm-ground: {exc}", file=sys.stderr)
        return exit_code_of(exc)
    except KeyboardInterrupt:
        print("swarm-ground: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
