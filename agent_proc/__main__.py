"""`swarm-agent` / `python -m agent_proc`: one formation agent driving one MAVLink vehicle.

    swarm-agent --fleet F --id I [--mavlink CONN] [--mavlink-out HOST:PORT] [--mavlink-key FILE]
                [--agent-port-base 14540] [--plant-port-base 14580] [zenoh args] [--log-level]

By default agent I binds udpin:0.0.0.0:<agent-port-base + I - 1> (where PX4 SITL vehicle I sends)
and sends to 127.0.0.1:<plant-port-base + I - 1> (where it listens). With --mavlink CONN any
pymavlink connection string is used as is; then --mavlink-out pins the replies to one address
(without it, pymavlink answers whoever it heard from). SIGTERM/SIGINT stop the agent cleanly
(exit 0) after leaving the vehicle as --on-exit says. SIGUSR1 cuts it off from Zenoh (its session
closed; it keeps commanding its vehicle), SIGUSR2 brings it back (`swarm run`'s isolate / rejoin).
"""

from __future__ import annotations

if __name__ == "__main__":  # `python -m agent_proc`; `swarm-agent` is agent_proc.main
    from agent_proc import set_agent_environment

    set_agent_environment()

import argparse  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402

from agent_proc.agent import AgentOptions  # noqa: E402
from agent_proc.isolation import ISOLATE_SIGNAL, REJOIN_SIGNAL, IsolationSwitch  # noqa: E402
from agent_proc.process import run  # noqa: E402
from swarm.errors import SwarmError  # noqa: E402
from swarm.mavlink.autopilot import AUTOPILOT_CHOICES  # noqa: E402
from swarm.mavlink.conventions import (  # noqa: E402
    DEFAULT_AGENT_PORT_BASE,
    DEFAULT_PLANT_PORT_BASE,
    default_connection,
    default_out,
    parse_out,
)
from swarm.mavlink.signing import load_key  # noqa: E402
from swarm.net import transport  # noqa: E402

__all__ = ["main", "build_parser", "options_from_args"]

# design.md: a CPU-busy Python thread adds ~5 ms of latency to the others at the default 5 ms
# switch interval. In real time the loop reads MAVLink itself; in lockstep the MAVLink reader
# runs next to the loop, and the config queryable's callback has a thread of its own.
SWITCH_INTERVAL_S = 0.0005


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm-agent",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="exit codes: 0 stopped on request, 1 vehicle absent or failure, 2 usage",
    )
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--id", dest="agent_id", type=int, required=True, help="agent id = vehicle id (1..n)")
    parser.add_argument("--mavlink", metavar="CONNECTION", help="pymavlink connection string")
    parser.add_argument("--mavlink-out", metavar="HOST:PORT", help="send every MAVLink packet here")
    parser.add_argument("--mavlink-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes)")
    parser.add_argument("--agent-port-base", type=int, default=DEFAULT_AGENT_PORT_BASE)
    parser.add_argument("--plant-port-base", type=int, default=DEFAULT_PLANT_PORT_BASE)
    parser.add_argument(
        "--vehicle-sysid", type=int, default=None,
        help="MAV_SYS_ID of the vehicle (default: the agent id; 0 = whichever answers)",
    )
    parser.add_argument(
        "--autopilot", choices=AUTOPILOT_CHOICES, default="auto",
        help="the vehicle's autopilot (default auto: from its HEARTBEAT, PX4 or ArduPilot)",
    )
    parser.add_argument(
        "--on-exit", choices=("hold", "land", "none"), default="hold",
        help="what the vehicle does when the agent stops while flying (default hold)",
    )
    parser.add_argument(
        "--vehicle-timeout", type=float, default=60.0, metavar="S",
        help="give up if the vehicle does not answer within S seconds (0 = keep trying)",
    )
    parser.add_argument(
        "--fault-drop", type=float, default=0.0, metavar="RATIO",
        help="experiments: drop this fraction of received neighbour states (seeded by the id)",
    )
    parser.add_argument(
        "--fault-delay-ms", type=float, default=0.0, metavar="MS",
        help="experiments: hold every received neighbour state back by MS milliseconds",
    )
    parser.add_argument(
        "--lockstep", action="store_true",
        help="simulated time from a lockstep plant (swarm-plant --lockstep): tick on its telemetry",
    )
    parser.add_argument(
        "--lockstep-timeout", type=float, default=5.0, metavar="S",
        help="lockstep: wall seconds to wait for a neighbour's state of the current tick (default 5)",
    )
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_zenoh_args(parser)
    return parser


def options_from_args(args: argparse.Namespace) -> AgentOptions:
    if args.agent_id < 1:
        raise SwarmError(f"--id {args.agent_id}: agent ids start at 1")
    if args.mavlink:
        connection = args.mavlink
        out = parse_out(args.mavlink_out) if args.mavlink_out else None
    else:
        connection = default_connection(args.agent_id, args.agent_port_base)
        out = parse_out(args.mavlink_out) if args.mavlink_out else default_out(
            args.agent_id, args.plant_port_base
        )
    sysid = args.agent_id if args.vehicle_sysid is None else (args.vehicle_sysid or None)
    if args.lockstep:
        problem = lockstep_link_problem(connection, out)
        if problem:
            raise SwarmError(f"--lockstep with --mavlink {connection}: {problem}")
    faults = transport.FaultInjection(
        drop_ratio=args.fault_drop, delay_s=args.fault_delay_ms / 1e3, seed=args.agent_id
    )
    return AgentOptions(
        fleet=args.fleet,
        agent_id=args.agent_id,
        mavlink=connection,
        mavlink_out=out,
        mavlink_key=load_key(args.mavlink_key) if args.mavlink_key else None,
        vehicle_sysid=sysid,
        autopilot=args.autopilot,
        zenoh=transport.ZenohOptions.from_args(args),
        on_exit=args.on_exit,
        vehicle_timeout_s=args.vehicle_timeout,
        faults=faults if faults.active else None,
        lockstep=args.lockstep,
        lockstep_timeout_s=args.lockstep_timeout,
    )


_LOOPBACK = ("127.", "localhost", "::1")


def lockstep_link_problem(connection: str, out: tuple[str, int] | None) -> str:
    """Why this MAVLink link cannot be a lockstep plant ('' if it can): real vehicles do not wait,
    so lockstep takes only UDP on this machine (a serial port or another host is a real link)."""
    scheme, _, rest = connection.partition(":")
    if scheme not in ("udpin", "udp", "udpout", "udpbcast"):
        return "lockstep needs the SITL plant over UDP on this machine; a serial or TCP link is a real autopilot"
    host = rest.rsplit(":", 1)[0]
    if scheme in ("udpout", "udpbcast") and not host.startswith(_LOOPBACK):
        return f"{host} is not this machine: real vehicles do not wait for a lockstep barrier"
    if out is not None and not out[0].startswith(_LOOPBACK):
        return f"--mavlink-out {out[0]} is not this machine: real vehicles do not wait for a lockstep barrier"
    return ""


def main(argv: list[str] | None = None) -> int:
    """Entry point of `swarm-agent`: parse, set up logging and signals, run(options)."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=args.log_level,
        format=f"%(asctime)s agent{args.agent_id} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logging.getLogger("agent").info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # `swarm run`'s isolate / rejoin faults: the handler only says what is wanted, the control
    # loop does it (agent_proc.isolation).
    isolation = IsolationSwitch()

    def on_isolation(signum: int, _frame: object) -> None:
        isolation.wanted = signum == ISOLATE_SIGNAL

    signal.signal(ISOLATE_SIGNAL, on_isolation)
    signal.signal(REJOIN_SIGNAL, on_isolation)
    try:
        opts = options_from_args(args)
        return run(opts, stop=stop, isolation=isolation)
    except SwarmError as exc:
        logging.getLogger("agent").error("%s", exc)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
