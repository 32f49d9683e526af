"""Helpers to drive a real plant process over real UDP (used by tests/test_plant*.py and
bench/bench_plant.py): start/stop the process, read its READY/STATUS lines, and a small
synchronous pymavlink client for one vehicle."""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink: signing needs MAVLink 2

from pymavlink import mavutil  # noqa: E402

from sitl_plant.plant import READY_TAG, STATUS_TAG  # noqa: E402
from swarm import process  # noqa: E402
from swarm.mavlink.commands import send_velocity_target  # noqa: E402
from swarm.mavlink.conventions import VELOCITY_MASK  # noqa: E402

__all__ = ["PlantProcess", "MavClient", "tagged_lines", "udp_ports_free", "free_udp_base"]

mavlink = mavutil.mavlink


def udp_ports_free(base: int, count: int) -> bool:
    for port in range(base, base + count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def free_udp_base(count: int, lo: int = 20000, hi: int = 60000) -> int:
    """A random base with base..base+count-1 free UDP ports on loopback right now."""
    import random

    rng = random.Random()
    for _ in range(500):
        base = rng.randrange(lo, hi - count)
        if udp_ports_free(base, count):
            return base
    raise RuntimeError(f"no free range of {count} UDP ports in {lo}..{hi}")


def tagged_lines(text: str, tag: str) -> list[dict[str, Any]]:
    """The JSON objects of every `<tag> {json}` line of a plant log."""
    out = []
    for line in text.splitlines():
        k = line.find(tag + " ")
        if k >= 0:
            try:
                out.append(json.loads(line[k + len(tag) + 1 :]))
            except json.JSONDecodeError:
                continue
    return out


class PlantProcess:
    """`python -m sitl_plant ARGS` in its own process group, logging to a file."""

    def __init__(self, args: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.args = list(args)
        self.log_path = Path(log_path)
        self.env = env
        self.proc: process.Child | None = None
        self.ready: dict[str, Any] = {}

    def start(self, timeout_s: float = 30.0) -> PlantProcess:
        self.proc = process.start(
            [sys.executable, "-m", "sitl_plant", *self.args], name="plant", log=self.log_path, env=self.env
        )
        self.ready = self._wait(lambda: (tagged_lines(self.log(), READY_TAG) or [None])[0], timeout_s, "PLANT_READY")
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def _wait(self, cond: Callable[[], Any], timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = cond()
            if value:
                return value
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"plant exited ({self.proc.returncode}) waiting for {what}:\n{self.log()[-3000:]}")
            time.sleep(0.02)
        raise TimeoutError(f"plant: no {what} after {timeout_s} s:\n{self.log()[-3000:]}")

    def status(self, timeout_s: float = 10.0) -> dict[str, Any]:
        """A fresh PLANT_STATUS (asked with SIGUSR1)."""
        before = len(tagged_lines(self.log(), STATUS_TAG))
        assert self.proc is not None
        if not self.proc.signal(signal.SIGUSR1):
            raise RuntimeError(f"plant exited ({self.proc.returncode}) before PLANT_STATUS:\n{self.log()[-3000:]}")

        def fresh() -> dict[str, Any] | None:
            lines = tagged_lines(self.log(), STATUS_TAG)
            return lines[-1] if len(lines) > before else None

        return self._wait(fresh, timeout_s, "PLANT_STATUS")

    def wait_status(self, cond: Callable[[dict[str, Any]], bool], timeout_s: float = 10.0) -> dict[str, Any]:
        """Ask for status until cond(status) holds (datagrams sent just before may still be
        in the plant's socket buffers); returns the last status either way."""
        deadline = time.monotonic() + timeout_s
        status = self.status()
        while not cond(status) and time.monotonic() < deadline:
            time.sleep(0.05)
            status = self.status()
        return status

    def stop(self, grace_s: float = process.DEFAULT_GRACE_S) -> int | None:
        """CONT + TERM to the plant's group, KILL after grace_s; its exit code."""
        return None if self.proc is None else self.proc.stop(grace_s)

    def __enter__(self) -> PlantProcess:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


class MavClient:
    """A synchronous pymavlink client of one vehicle: listens on its agent port."""

    def __init__(
        self,
        listen_port: int,
        target_system: int,
        key: bytes | None = None,
        source_system: int = 255,
        source_component: int = 190,
    ) -> None:
        self.target = target_system
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{listen_port}",
            source_system=source_system,
            source_component=source_component,
        )
        self.conn.mav.robust_parsing = True
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)
        self.latest: dict[str, Any] = {}
        self.received: list[tuple[int, Any]] = []  # (recv ns, msg), when recording
        self.recording = False
        self.bad_data = 0
        self.acks: list[Any] = []

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def pump(self, timeout_s: float = 0.0) -> None:
        """Read everything available (waiting up to timeout_s for the first datagram)."""
        if timeout_s > 0:
            self.conn.select(timeout_s)
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad_data += 1
                continue
            if msg.get_srcSystem() != self.target:
                continue
            self.latest[kind] = msg
            if kind == "COMMAND_ACK":
                self.acks.append(msg)
            if self.recording:
                self.received.append((time.time_ns(), msg))

    def wait(
        self,
        kind: str,
        cond: Callable[[Any], bool] = lambda m: True,
        timeout_s: float = 5.0,
        fresh: bool = True,
    ) -> Any:
        """The first message of `kind` satisfying cond, received after this call (fresh) or
        the latest one already received (fresh=False, for replies read by an earlier call)."""
        deadline = time.monotonic() + timeout_s
        if fresh:
            self.latest.pop(kind, None)
        while time.monotonic() < deadline:
            self.pump(0.02)
            msg = self.latest.get(kind)
            if msg is not None and cond(msg):
                return msg
        raise TimeoutError(f"no {kind} from vehicle {self.target} within {timeout_s} s")

    def command(self, command: int, *params: float, timeout_s: float = 3.0, target_system: int | None = None) -> int:
        """COMMAND_LONG; returns the MAV_RESULT of its COMMAND_ACK."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.acks.clear()
        self.conn.mav.command_long_send(
            self.target if target_system is None else target_system, 1, command, 0, *p
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.pump(0.02)
            for ack in self.acks:
                if ack.command == command:
                    return int(ack.result)
        raise TimeoutError(f"no COMMAND_ACK for command {command} from vehicle {self.target}")

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def setpoint(
        self,
        vx: float,
        vy: float,
        vz: float,
        frame: int = mavlink.MAV_FRAME_BODY_NED,
        mask: int = VELOCITY_MASK,
        yaw: float = 0.0,
        yaw_rate: float = 0.0,
        target_system: int | None = None,
    ) -> int:
        """Send one velocity setpoint; returns the send time (wall clock ns)."""
        send_velocity_target(
            self.conn.mav,
            self.target if target_system is None else target_system,
            1,
            (vx, vy, vz),
            frame=frame,
            type_mask=mask,
            yaw_rad=yaw,
            yaw_rate_rad_s=yaw_rate,
        )
        return time.time_ns()

    def stream(self, duration_s: float, rate_hz: float = 50.0, **setpoint: Any) -> int:
        """Stream a setpoint for duration_s while reading; returns the last send time (ns)."""
        period_s = 1.0 / rate_hz
        start = time.monotonic()
        end = start + duration_s
        k = 0
        last = 0
        while time.monotonic() < end:
            last = self.setpoint(**setpoint)
            k += 1
            slot = start + k * period_s
            while (remaining := slot - time.monotonic()) > 0:
                self.pump(remaining)
        return last

    def heading_mode(self) -> int:
        hb = self.wait("HEARTBEAT")
        return int(hb.custom_mode)
