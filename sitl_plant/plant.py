"""The SITL plant process: N simulated PX4 or ArduPilot Copter vehicles behind real UDP MAVLink,
truth on Zenoh.

One thread, one selector over one nonblocking UDP socket per vehicle (the loop here; socket I/O
and telemetry packing in sitl_plant.radio; message handling in sitl_plant.dispatch):
- integration of every vehicle at `rate_hz` (vectorized numpy, fleet.Fleet.step);
- telemetry at `telemetry_hz`: LOCAL_POSITION_NED, GLOBAL_POSITION_INT and ATTITUDE, framed by
  swarm.mavlink.codec (struct + C CRC, no pymavlink object on the hot path) and sent as one
  datagram per vehicle and destination (`bundle`; MAVLink over UDP may carry several packets in
  a datagram and pymavlink/MAVSDK parse them; bundle=False sends one packet per datagram);
- at 1 Hz: HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, GPS_RAW_INT, BATTERY_STATUS,
  HOME_POSITION;
- whatever arrives is parsed and checked (CRC, signature), dispatched, answered to its sender.
Each vehicle reads at most `rx_budget` datagrams per wake-up, so a flood on one port can neither
stall the simulation nor starve the other vehicles (the kernel drops the excess).

Ports (PX4 SITL convention, the same for both personalities): vehicle i (system id i, component 1) listens on
plant_port_base+i-1 and sends to host:agent_port_base+i-1, and to host:gcs_port (0 = none) so a
ground station sees the whole swarm. Replies (COMMAND_ACK, PARAM_VALUE, requested messages) go
to the address the request came from.

Ground truth (world NED) is published on keys.plant_truth(fleet) at the telemetry rate, with
t = seconds since the t0 of the last "start" fleet command (None before one).
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from sitl_plant.dispatch import DispatchMixin
from sitl_plant.fleet import Fleet, FleetParams, Mode
from sitl_plant.initial import grid_positions, initial_conditions
from sitl_plant.lockstep import LockstepLoop
from sitl_plant.radio import SO_TIMESTAMPNS, RadioMixin
from sitl_plant.safety import SafetyWatch
from swarm.clock import NS_PER_S, SIM_EPOCH_NS, Clock, ManualClock, WallClock
from swarm.errors import VehicleError
from swarm.geo import Geodetic
from swarm.mavlink import codec, signing
from swarm.mavlink.conventions import (
    DEFAULT_AGENT_PORT_BASE,
    DEFAULT_GCS_PORT,
    DEFAULT_PLANT_PORT_BASE,
)
from swarm.mavlink.udp import NameCache
from swarm.messages import FleetCommand, TruthFrame, TruthVehicle
from swarm.net import keys

__all__ = ["PlantOptions", "Plant", "initial_conditions", "grid_positions", "STATUS_TAG", "READY_TAG"]

_log = logging.getLogger("sitl_plant")

STATUS_TAG = "PLANT_STATUS"
READY_TAG = "PLANT_READY"


@dataclass(frozen=True)
class PlantOptions:
    """Everything the plant needs; built from the CLI by sitl_plant.__main__."""

    vehicles: int
    fleet: str = "default"
    scenario: str | None = None
    rate_hz: float = 250.0
    telemetry_hz: float = 50.0
    tau_s: float = 0.0
    max_speed_m_s: float = 0.0
    offboard_loss_s: float = 0.5
    host: str = "127.0.0.1"
    bind: str = "0.0.0.0"
    agent_port_base: int = DEFAULT_AGENT_PORT_BASE
    plant_port_base: int = DEFAULT_PLANT_PORT_BASE
    gcs_port: int = DEFAULT_GCS_PORT
    mavlink_key: str | None = None
    seed: int = 0
    grid_spacing_m: float = 5.0
    origin: Geodetic = Geodetic(47.397742, 8.545594, 488.0)
    zenoh: Any = None  # transport.ZenohOptions, or None for --no-zenoh
    status_interval_s: float = 10.0
    bundle: bool = True
    rx_budget: int = 64
    ground_ned_m: tuple[tuple[float, float, float], ...] | None = None  # overrides grid/scenario
    headings_rad: tuple[float, ...] | None = None
    # "px4" or "ardupilot" for every vehicle, or one per vehicle (a mixed fleet).
    autopilot: tuple[str, ...] = ("px4",)
    guided_timeout_s: float = 3.0  # ArduPilot vehicles' GUID_TIMEOUT
    # Lockstep simulated time (sitl_plant.lockstep): the plant owns sim time.
    lockstep: bool = False
    speed: float | None = None  # lockstep pacing: X times wall time; None = as fast as possible
    lockstep_timeout_s: float = 10.0  # wall seconds a vehicle may keep the barrier waiting
    lockstep_period_ms: int = 20  # one control period: the agents' rate must match
    lockstep_gated: bool = False  # sim time waits for `swarm run`'s fault gates (swarm.net.gate)

    def autopilots(self) -> tuple[str, ...]:
        """The personality of each vehicle 1..n."""
        return self.autopilot * self.vehicles if len(self.autopilot) == 1 else self.autopilot

    def validate(self) -> None:
        def bad(name: str, value: object, why: str) -> None:
            raise VehicleError(f"--{name.replace('_', '-')} {value!r}: {why}")

        if self.vehicles < 1 or self.vehicles > 250:
            bad("vehicles", self.vehicles, "must be 1..250 (system ids are one byte; 255 is the GCS)")
        for name in ("rate_hz", "telemetry_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 2000):
                bad(name, v, "must be in (0, 2000]")
        if self.telemetry_hz > self.rate_hz:
            bad("telemetry_hz", self.telemetry_hz, f"must not exceed --rate-hz {self.rate_hz}")
        for name in ("tau_s", "max_speed_m_s", "offboard_loss_s", "grid_spacing_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad(name, v, "must be a finite number >= 0")
        if self.offboard_loss_s <= 0:
            bad("offboard_loss_s", self.offboard_loss_s, "must be > 0")
        if self.speed is not None and not (math.isfinite(self.speed) and self.speed > 0):
            bad("speed", self.speed, "must be > 0 (or max)")
        if not (math.isfinite(self.lockstep_timeout_s) and self.lockstep_timeout_s > 0):
            bad("lockstep_timeout", self.lockstep_timeout_s, "must be > 0")
        if not (math.isfinite(self.guided_timeout_s) and self.guided_timeout_s > 0):
            bad("guid_timeout_s", self.guided_timeout_s, "must be > 0")
        names = ",".join(self.autopilot)
        if len(self.autopilot) not in (1, self.vehicles):
            bad("autopilot", names, f"give one autopilot or one per vehicle ({self.vehicles})")
        for k, name in enumerate(self.autopilot):
            if name not in ("px4", "ardupilot"):
                where = f" (vehicle {k + 1})" if len(self.autopilot) > 1 else ""
                bad("autopilot", names, f"{name!r}{where} is neither px4 nor ardupilot")
        for name in ("agent_port_base", "plant_port_base"):
            v = getattr(self, name)
            if not (1 <= v and v + self.vehicles - 1 <= 65535):
                bad(name, v, f"ports {v}..{v + self.vehicles - 1} must be in 1..65535")
        if not 0 <= self.gcs_port <= 65535:
            bad("gcs_port", self.gcs_port, "must be 0 (off) or a port")
        lo, hi = self.plant_port_base, self.plant_port_base + self.vehicles - 1
        if self.host in ("127.0.0.1", "localhost") and self.bind in ("0.0.0.0", "127.0.0.1"):
            a_lo, a_hi = self.agent_port_base, self.agent_port_base + self.vehicles - 1
            if a_lo <= hi and lo <= a_hi:
                bad("agent_port_base", a_lo, f"agent ports {a_lo}..{a_hi} overlap plant ports {lo}..{hi}")
            if lo <= self.gcs_port <= hi:
                bad("gcs_port", self.gcs_port, f"is one of the plant ports {lo}..{hi}")


@dataclass
class _Counters:
    values: dict[str, int] = field(default_factory=dict)

    def bump(self, what: str, k: int = 1) -> None:
        self.values[what] = self.values.get(what, 0) + k


class Plant(DispatchMixin, RadioMixin):
    """The process body. `open()` binds everything, `run()` loops until `stop()`."""

    def __init__(self, cfg: PlantOptions, clock: Clock | None = None) -> None:
        cfg.validate()
        self.cfg = cfg
        if clock is None:
            # Lockstep: sim time, moved only by the barrier loop (sitl_plant.lockstep).
            clock = ManualClock(SIM_EPOCH_NS) if cfg.lockstep else WallClock()
        self.clock = clock
        self.n = cfg.vehicles
        self.counters = _Counters()
        self.rx_errors: dict[str, int] = {}
        self.refusals: dict[str, int] = {}
        self._stop = False
        self._status_requested = False
        self._socks: list[socket.socket] = []
        self._sel: selectors.BaseSelector | None = None
        self._session: Any = None
        self._truth_pub: Any = None
        self._cmd_inbox: Any = None
        self._token: Any = None
        self._drops: Any = None
        self._t0_ns: int | None = None
        self._started_ns = 0
        self._ticks = 0
        self._steps = 0
        self._step_ns = int(round(NS_PER_S / cfg.rate_hz))
        self._next_step = 0
        self._max_catchup = max(1, int(cfg.rate_hz // 4))
        # Kernel arrival stamps are on the wall clock: only usable when the plant runs on it.
        self._stamped = isinstance(self.clock, WallClock)
        self._json = msgspec.json.Encoder()
        ground, headings = initial_conditions(cfg)
        params = FleetParams(
            tau_s=cfg.tau_s,
            max_speed_m_s=cfg.max_speed_m_s,
            offboard_loss_s=cfg.offboard_loss_s,
            guided_timeout_s=cfg.guided_timeout_s,
            origin=cfg.origin,
        )
        self.boot_ns = self.clock.now_ns()
        self.fleet = Fleet(ground, headings, params, self.boot_ns, cfg.autopilots())
        ids = range(1, self.n + 1)
        key_of = signing.load_keys(cfg.mavlink_key, ids) if cfg.mavlink_key else {}
        self._signing = [codec.Signing(key_of[i]) if i in key_of else None for i in ids]
        self._packers = [codec.Packer(i, 1, self._signing[i - 1]) for i in ids]
        self._names = NameCache([self._destination(i) for i in (*ids, 0)])
        self._agent_addr = [(None, cfg.agent_port_base + i - 1) for i in ids]
        self._gcs_addr = (None, cfg.gcs_port) if cfg.gcs_port else None
        self._refresh_destinations()
        self._lockstep: LockstepLoop | None = LockstepLoop(self) if cfg.lockstep else None
        self.safety = SafetyWatch.from_scenario_path(cfg.scenario)  # the scenario's [safety], judged on the truth

    # --- lifecycle -----------------------------------------------------------------------
    def open(self) -> Plant:
        sel = selectors.DefaultSelector()
        try:
            for i in range(self.n):
                port = self.cfg.plant_port_base + i
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    s.bind((self.cfg.bind, port))
                except OSError as exc:
                    s.close()
                    raise VehicleError(
                        f"vehicle {i + 1}: cannot bind UDP {self.cfg.bind}:{port}: {exc.strerror}"
                    ) from None
                s.setblocking(False)
                if self._stamped:
                    try:
                        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                    except OSError:
                        self._stamped = False
                self._socks.append(s)
                sel.register(s, selectors.EVENT_READ, i)
            self._sel = sel
            if self.cfg.zenoh is not None:
                self._open_zenoh()
        except BaseException:
            self.close()
            raise
        return self

    def _open_zenoh(self) -> None:
        from swarm.net import transport

        self._session = transport.open_session(self.cfg.zenoh)
        self._drops = transport.DropCounter()
        self._truth_pub = transport.StatePublisher(self._session, keys.plant_truth(self.cfg.fleet))
        self._cmd_inbox = transport.Inbox(
            self._session, keys.fleet_cmd(self.cfg.fleet), FleetCommand, self._drops
        )

    def declare_alive(self) -> None:
        """The liveliness token (after open: the launcher starts agents once it appears)."""
        if self._session is not None:
            from swarm.net import transport

            self._token = transport.declare_alive(self._session, self.cfg.fleet, "plant", "0")

    def close(self) -> None:
        for obj in (self._token, self._cmd_inbox, self._truth_pub):
            if obj is None:
                continue
            try:
                obj.undeclare() if hasattr(obj, "undeclare") else obj.close()
            except Exception as exc:  # closing must go on whatever Zenoh says
                _log.debug("closing %r: %r", obj, exc)
        self._token = self._cmd_inbox = self._truth_pub = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:
                _log.debug("closing the zenoh session: %r", exc)
            self._session = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None
        for s in self._socks:
            s.close()
        self._socks = []
        self._names.close()

    def __enter__(self) -> Plant:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def stop(self) -> None:
        """Ask run() to return (safe from a signal handler)."""
        self._stop = True

    def request_status(self) -> None:
        """Log a status line at the next loop turn (safe from a signal handler)."""
        self._status_requested = True

    # --- the loop ------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> None:
        """Simulate until stop() (or for duration_s)."""
        if self._lockstep is not None:
            self._lockstep.run(duration_s)
            return
        if self._sel is None:
            raise VehicleError("Plant.run() before open()")
        clock = self.clock
        step_ns = self._step_ns
        tel_ns = int(round(NS_PER_S / self.cfg.telemetry_hz))
        status_ns = int(self.cfg.status_interval_s * NS_PER_S) if self.cfg.status_interval_s > 0 else 0
        now = clock.now_ns()
        self._started_ns = now
        end_ns = now + int(duration_s * NS_PER_S) if duration_s is not None else None
        self._next_step = now + step_ns
        next_tel = now
        next_slow = now
        next_status = now + status_ns if status_ns else None
        select = self._sel.select
        fleet = self.fleet
        while not self._stop:
            now = clock.now_ns()
            if end_ns is not None and now >= end_ns:
                break
            if now >= self._next_step + step_ns and self._stamped:
                # Woken more than a period late: the machine did not run the plant. The
                # datagrams that queued meanwhile are applied at their kernel arrival times,
                # as the vehicles would have, instead of all at once after the gap.
                self._catch_up(now)
            stepped = now >= self._next_step
            if stepped:
                self._advance_to(now)
            if now >= next_tel:
                self._send_telemetry(now)
                self._publish_truth(now)
                self._poll_commands()
                next_tel += tel_ns
                if next_tel <= now:
                    # More than a period late (CPU starved): skip the missed ticks but stay on
                    # the original schedule.
                    missed = (now - next_tel) // tel_ns + 1
                    self.counters.bump("telemetry_late", int(missed))
                    next_tel += missed * tel_ns
            elif stepped and fleet.msg_interval_explicit.any():
                # SET_MESSAGE_INTERVAL rates between the ticks, sent on the step grid (the
                # fleet stands at a step, as at a tick): at most one step late.
                due = fleet.next_message_due_ns()
                if due is not None and now >= due:
                    self._send_telemetry(now, regular=False)
            if now >= next_slow:
                self._send_slow(now)
                next_slow += NS_PER_S
                if next_slow <= now:
                    next_slow = now + NS_PER_S
            if fleet.events:
                for text in fleet.events:
                    _log.info("%s", text)
                fleet.events.clear()
            if self._status_requested or (next_status is not None and now >= next_status):
                self._status_requested = False
                self.log_status()
                if next_status is not None:
                    next_status = now + status_ns
            wake = min(self._next_step, next_tel, next_slow)
            timeout_s = max(0.0, (wake - clock.now_ns()) / NS_PER_S)
            for key, _mask in select(timeout_s):
                self._receive(key.data)

    def _advance_to(self, t_ns: int) -> None:
        """Integrate on the step grid up to t_ns (the grid point at or before it)."""
        step_ns = self._step_ns
        k = (t_ns - self._next_step) // step_ns + 1
        if k <= 0:
            return
        fleet = self.fleet
        dt_s = step_ns / NS_PER_S
        max_catchup = self._max_catchup
        if k > max_catchup:
            # Far behind: integrate the lost time in one exact step (velocities are held).
            self.counters.bump("late_steps", int(k - max_catchup))
            fleet.step(dt_s * (k - max_catchup + 1))
            k_run = max_catchup - 1
        else:
            k_run = k
        for _ in range(int(k_run)):
            fleet.step(dt_s)
        self._steps += int(k)
        self._next_step += k * step_ns
        at = self._next_step - step_ns  # the time the fleet now stands at
        for i in fleet.supervise(at):
            # Like a command's mode change, tell the clients at once.
            self._send_heartbeat_now(i, at, self._agent_addr[i])

    def _catch_up(self, now: int) -> None:
        """Drain every socket and apply the datagrams in arrival order, integrating between."""
        queued: list[tuple[int, int, bytes, tuple[str, int]]] = []
        for i in range(self.n):
            queued += [(ts, i, data, addr) for ts, data, addr in self._read(i)]
        if not queued:
            return
        self.counters.bump("catch_ups")
        self.counters.bump("late_datagrams", len(queued))
        queued.sort(key=lambda q: q[0])
        for ts, i, data, addr in queued:
            ts = min(ts, now)
            self._advance_to(ts)
            self._handle(i, data, addr, ts)

    def _receive(self, i: int) -> None:
        step_ns = self._step_ns
        for ts, data, addr in self._read(i):
            if ts >= self._next_step + step_ns:
                self.counters.bump("late_datagrams")
                self._advance_to(ts)  # arrived while this loop was late: integrate up to it
            self._handle(i, data, addr, ts)

    def _handle(self, i: int, data: bytes, addr: tuple[str, int], now: int) -> None:
        errors = self.rx_errors
        bump = self.counters.bump
        bump("datagrams_rx")
        before = sum(errors.values())
        frames = codec.parse_datagram(data, self._signing[i], now, errors)
        if sum(errors.values()) != before:
            bump("bad_datagrams")
        for fr in frames:
            try:
                self._dispatch(i, fr, addr, now)
            except Exception as exc:  # a message we mis-handle must not stop the plant
                bump("handler_errors")
                _log.warning("vehicle %d: message %d from %s: %r", i + 1, fr.msgid, addr, exc)

    # --- zenoh ---------------------------------------------------------------------------
    def _poll_commands(self) -> None:
        if self._cmd_inbox is None:
            return
        for _key, cmd in self._cmd_inbox.drain():
            if cmd.kind == "start":
                t0 = cmd.t0_ns if cmd.t0_ns is not None else cmd.issued_ns
                if t0 != self._t0_ns:
                    self._t0_ns = t0
                    _log.info("start command %s: mission t0 = %d ns", cmd.cmd_id, t0)

    def truth_frame(self, now: int) -> TruthFrame:
        fleet = self.fleet
        pos = fleet.pos.tolist()
        vel = fleet.vel.tolist()
        yaw = fleet.yaw.tolist()
        t = (now - self._t0_ns) / NS_PER_S if self._t0_ns is not None else None
        return TruthFrame(
            stamp_ns=now,
            t=t,
            vehicles=[
                TruthVehicle(id=i + 1, position=pos[i], velocity=vel[i], yaw=yaw[i]) for i in range(self.n)
            ],
        )

    def _publish_truth(self, now: int) -> None:
        if self._truth_pub is None:
            return
        fleet = self.fleet
        if not (np.isfinite(fleet.pos).all() and np.isfinite(fleet.vel).all() and np.isfinite(fleet.yaw).all()):
            self.counters.bump("truth_nonfinite")
            return
        if self.safety is not None and self._t0_ns is not None:
            self.safety.observe((now - self._t0_ns) / NS_PER_S, fleet.pos)
        # Finiteness is checked above on the arrays, so msgspec's encoder can be used directly
        # (messages.encode would re-walk the frame looking for NaN because t may be null).
        try:
            self._truth_pub.put_bytes(self._json.encode(self.truth_frame(now)))
        except Exception as exc:  # a congested or closing session must not stop the plant
            self.counters.bump("truth_put_errors")
            _log.debug("truth put: %r", exc)

    # --- status --------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Counters and a summary of the fleet (also logged as `PLANT_STATUS {json}`)."""
        fleet = self.fleet
        now = self.clock.now_ns()
        c = dict(self.counters.values)
        signature_failures = sum(self.rx_errors.get(k, 0) for k in ("unsigned", "bad_signature", "replay"))
        modes: dict[str, int] = {}
        for m in fleet.mode.tolist():
            name = Mode(m).name
            modes[name] = modes.get(name, 0) + 1
        return {
            "vehicles": self.n,
            "uptime_s": round((now - self.boot_ns) / NS_PER_S, 3),
            "steps": self._steps,
            "telemetry_ticks": self._ticks,
            "armed": int(fleet.armed.sum()),
            "modes": modes,
            "bad_datagrams": c.get("bad_datagrams", 0),
            "setpoints_refused": c.get("setpoints_refused", 0),
            "signature_failures": signature_failures,
            "counters": c,
            "rx_errors": dict(self.rx_errors),
            "setpoint_refusals": dict(self.refusals),
            "autopilot": dict(fleet.counters),
            "zenoh_drops": self._drops.counts if self._drops is not None else {},
            "t0_ns": self._t0_ns,
            **({"lockstep": self._lockstep.status()} if self._lockstep is not None else {}),
            **({"safety": self.safety.status()} if self.safety is not None else {}),
        }

    def log_status(self) -> None:
        _log.info("%s %s", STATUS_TAG, json.dumps(self.status(), sort_keys=True))

    def ready_info(self) -> dict[str, Any]:
        return {
            "vehicles": self.n,
            "boot_ns": self.boot_ns,
            "plant_ports": [self.cfg.plant_port_base, self.cfg.plant_port_base + self.n - 1],
            "agent_ports": [self.cfg.agent_port_base, self.cfg.agent_port_base + self.n - 1],
            "gcs_port": self.cfg.gcs_port,
            "signing": any(s is not None for s in self._signing),
            "zenoh": self._session is not None,
            "fleet": self.cfg.fleet,
            "autopilots": list(self.fleet.autopilots),
            "home_ned_m": self.fleet.home_ned.tolist(),
            "headings_rad": self.fleet.yaw.tolist(),
        }
