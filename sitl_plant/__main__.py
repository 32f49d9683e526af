"""`swarm-plant` / `python -m sitl_plant`: N simulated PX4 or ArduPilot vehicles over UDP MAVLink.

    swarm-plant --vehicles 4 --fleet demo                       # PX4 default ports
    swarm-plant --vehicles 4 --fleet demo --autopilot ardupilot # ArduCopter, the same ports
    swarm-plant --vehicles 4 --autopilot px4,px4,ardupilot,ardupilot   # a mixed fleet
    swarm-plant --vehicles 4 --fleet demo --scenario scenarios/paper_square.toml --no-zenoh

Logs go to stderr. Lines `PLANT_READY {json}` (once, when every port is bound) and
`PLANT_STATUS {json}` (every --status-interval-s, on SIGUSR1 and on exit) carry machine-readable
state: counters of bad datagrams, refused setpoints, signature failures and more.
SIGINT/SIGTERM stop the plant cleanly (exit code 0).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys

from sitl_plant.plant import READY_TAG, Plant, PlantOptions
from swarm.errors import SwarmError
from swarm.geo import Geodetic
from swarm.mavlink.conventions import (
    DEFAULT_AGENT_PORT_BASE,
    DEFAULT_GCS_PORT,
    DEFAULT_PLANT_PORT_BASE,
)

__all__ = ["main", "build_parser", "options_from_args", "run"]

_log = logging.getLogger("sitl_plant")


def _origin(text: str) -> Geodetic:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: expected LAT,LON,ALT") from None
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"--origin {text!r}: latitude or longitude out of range")
    return Geodetic(lat, lon, alt)


def build_parser() -> argparse.ArgumentParser:
    from swarm.net.transport import add_zenoh_args

    p = argparse.ArgumentParser(
        prog="swarm-plant",
        description="SITL kinematic plant: N PX4- or ArduCopter-like vehicles over UDP MAVLink, truth on Zenoh.",
    )
    p.add_argument("--vehicles", type=int, default=None, help="number of vehicles (default: the scenario's)")
    p.add_argument("--fleet", default="default", help="fleet name (Zenoh keys swarm/<fleet>/...)")
    p.add_argument("--scenario", default=None, metavar="FILE", help="initial positions/headings from [initial]")
    p.add_argument("--rate-hz", type=float, default=250.0, help="integration rate (default 250)")
    p.add_argument("--telemetry-hz", type=float, default=50.0, help="position/attitude telemetry rate (default 50)")
    p.add_argument("--tau-s", type=float, default=0.0, help="first-order velocity time constant (0: ideal)")
    p.add_argument("--max-speed-m-s", type=float, default=0.0, help="speed limit (0: none)")
    p.add_argument("--offboard-loss-s", type=float, default=0.5, help="setpoint loss time before HOLD (COM_OF_LOSS_T)")
    p.add_argument(
        "--autopilot", default=None, metavar="px4|ardupilot[,...]",
        help="the vehicles' personality: one for all, or one per vehicle (e.g. px4,px4,ardupilot,ardupilot);"
        " default: the scenario's [agents] autopilot, else px4",
    )
    p.add_argument(
        "--guid-timeout-s", type=float, default=3.0,
        help="ArduPilot vehicles: GUID_TIMEOUT, setpoint loss before they stop (default 3)",
    )
    p.add_argument(
        "--host", default="127.0.0.1",
        help="destination host of agents and ground station; {id} is replaced by the vehicle id"
        " (e.g. agent{id} in docker-compose)",
    )
    p.add_argument("--bind", default="0.0.0.0", help="address the vehicle ports bind to")
    p.add_argument(
        "--agent-port-base", type=int, default=DEFAULT_AGENT_PORT_BASE, help="vehicle i sends to this + i - 1"
    )
    p.add_argument(
        "--plant-port-base", type=int, default=DEFAULT_PLANT_PORT_BASE, help="vehicle i listens on this + i - 1"
    )
    p.add_argument(
        "--gcs-port", type=int, default=DEFAULT_GCS_PORT, help="ground station port for the whole swarm (0: off)"
    )
    p.add_argument(
        "--mavlink-key",
        default=None,
        metavar="PATH",
        help="MAVLink 2 signing: a key file (all vehicles), a directory of vehicle_<id>.key files, "
        "or a path with {id}; 32 raw bytes or 64 hex digits per file",
    )
    p.add_argument("--seed", type=int, default=0, help="random headings of the default grid")
    p.add_argument("--grid-spacing-m", type=float, default=5.0, help="spacing of the default grid")
    p.add_argument(
        "--origin",
        type=_origin,
        default=Geodetic(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="geodetic world origin (default: PX4 SITL's 47.397742,8.545594,488.0)",
    )
    p.add_argument("--status-interval-s", type=float, default=10.0, help="period of PLANT_STATUS lines (0: only on SIGUSR1/exit)")
    p.add_argument("--no-bundle", action="store_true", help="one MAVLink packet per UDP datagram")
    p.add_argument("--no-zenoh", action="store_true", help="no truth publication, no fleet commands")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    ls = p.add_argument_group("lockstep simulated time (sitl_plant.lockstep)")
    ls.add_argument("--lockstep", action="store_true", help="own simulated time: step only when every vehicle sent its setpoint")
    ls.add_argument("--speed", type=speed_arg, default=None, metavar="X|max",
                    help="lockstep pacing: X times wall time when it can keep up; max (default): no pacing")
    ls.add_argument("--lockstep-timeout", type=float, default=10.0, metavar="S",
                    help="wall seconds a vehicle may keep the barrier waiting before it is dropped (default 10)")
    ls.add_argument("--lockstep-gated", action="store_true",
                    help="fault gates (swarm run with [[faults]]): sim time starts once they are armed on plant/gate")
    ls.add_argument("--lockstep-period-ms", type=int, default=None, metavar="MS",
                    help="the control period one step advances (default: the scenario's agents.rate_hz, else 20)")
    add_zenoh_args(p)
    return p


def speed_arg(text: str) -> float | None:
    """--speed X|max: a positive factor, or None for max."""
    if text.strip().lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--speed {text!r}: expected a number > 0 or max") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"--speed {text!r}: expected a number > 0 or max")
    return value


def lockstep_period_ms(rate_hz: float) -> int:
    """The lockstep period of a control rate; refuses a rate whose period is not a whole ms."""
    period_ms = 1000.0 / rate_hz
    if abs(period_ms - round(period_ms)) > 1e-9 or round(period_ms) < 1:
        raise SwarmError(
            f"rate {rate_hz:g} Hz: its period {period_ms:g} ms is not a whole number of ms,"
            " which lockstep needs (time_boot_ms carries the tick)"
        )
    return int(round(period_ms))


def _period_ms(args: argparse.Namespace) -> int:
    if args.lockstep_period_ms is not None:
        return args.lockstep_period_ms
    if args.scenario is not None and args.lockstep:
        from swarm.formation.scenario import load_scenario

        return lockstep_period_ms(load_scenario(args.scenario).rate_hz)
    return 20


def options_from_args(args: argparse.Namespace) -> PlantOptions:
    from swarm.net.transport import ZenohOptions

    vehicles = args.vehicles
    if vehicles is None:
        if args.scenario is None:
            raise SwarmError("--vehicles is required without --scenario")
        from sitl_plant.initial import scenario_agent_count

        vehicles = scenario_agent_count(args.scenario)
    return PlantOptions(
        vehicles=vehicles,
        fleet=args.fleet,
        scenario=args.scenario,
        rate_hz=args.rate_hz,
        telemetry_hz=args.telemetry_hz,
        tau_s=args.tau_s,
        max_speed_m_s=args.max_speed_m_s,
        offboard_loss_s=args.offboard_loss_s,
        autopilot=_autopilots(args),
        guided_timeout_s=args.guid_timeout_s,
        host=args.host,
        bind=args.bind,
        agent_port_base=args.agent_port_base,
        plant_port_base=args.plant_port_base,
        gcs_port=args.gcs_port,
        mavlink_key=args.mavlink_key,
        seed=args.seed,
        grid_spacing_m=args.grid_spacing_m,
        origin=args.origin,
        zenoh=None if args.no_zenoh else ZenohOptions.from_args(args),
        status_interval_s=args.status_interval_s,
        bundle=not args.no_bundle,
        lockstep=args.lockstep,
        speed=args.speed,
        lockstep_timeout_s=args.lockstep_timeout,
        lockstep_gated=args.lockstep_gated,
        lockstep_period_ms=_period_ms(args),
    )


def _autopilots(args: argparse.Namespace) -> tuple[str, ...]:
    if args.autopilot is not None:
        return tuple(a.strip() for a in args.autopilot.split(","))
    if args.scenario is not None:
        from swarm.formation.scenario import load_scenario

        return load_scenario(args.scenario).autopilots or ("px4",)
    return ("px4",)


def run(options: PlantOptions) -> int:
    """Open, announce, simulate until SIGINT/SIGTERM, close; returns the exit code."""
    plant = Plant(options)
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: plant.stop())
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: plant.request_status())
    try:
        with plant:
            plant.declare_alive()
            _log.info("%s %s", READY_TAG, json.dumps(plant.ready_info()))
            try:
                plant.run()
            finally:
                plant.log_status()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s sitl_plant %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    # A CPU-busy loop in this thread delays Zenoh's Python callbacks (the command inbox);
    # a short switch interval keeps that small.
    sys.setswitchinterval(0.001)
    try:
        return run(options_from_args(args))
    except SwarmError as exc:
        print(f"swarm-plant: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
