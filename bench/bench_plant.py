"""SITL plant: how many vehicles one core simulates at full telemetry rate.

For each fleet size a plant process runs (pinned to one CPU when the machine has two or more);
this process listens on every agent port (pinned to another CPU) and counts LOCAL_POSITION_NED
packets per vehicle. Reported per configuration: the plant's CPU use (psutil cpu_percent over
the window, 100 = one core), the achieved LOCAL_POSITION_NED rate per vehicle (min / median),
the plant's own lateness counters, and optionally the load of incoming setpoints
(--setpoint-hz: each vehicle also receives velocity setpoints, as from its agent).

    python -m bench.bench_plant [--vehicles 10,100,250] [--seconds 10] [--telemetry-hz 50]
                                [--setpoint-hz 0] [--zenoh] [--with-load] [--json]
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from bench.common import emit, write_results
from sitl_plant.testing import PlantProcess, free_udp_base
from swarm.mavlink import codec

__all__ = ["main", "count_local_position"]

_LOCAL_POSITION_NED = 32


def count_local_position(data: bytes) -> int:
    """LOCAL_POSITION_NED frames in a datagram (header walk; the plant's framing is trusted)."""
    n = len(data)
    pos = 0
    count = 0
    while pos + 12 <= n and data[pos] == codec.MAGIC_V2:
        plen = data[pos + 1]
        signed = data[pos + 2] & codec.IFLAG_SIGNED
        if data[pos + 7] == _LOCAL_POSITION_NED and data[pos + 8] == 0 and data[pos + 9] == 0:
            count += 1
        pos += 12 + plen + (13 if signed else 0)
    return count


try:
    _CPUS = sorted(os.sched_getaffinity(0))
except AttributeError:  # not Linux
    _CPUS = []


def _pin(pid: int, which: int) -> bool:
    """Pin a process to the which-th CPU this benchmark started with (if there are two)."""
    if len(_CPUS) < 2:
        return False
    try:
        os.sched_setaffinity(pid, {_CPUS[which]})
        return True
    except OSError:
        return False


def run_one(vehicles: int, seconds: float, telemetry_hz: float, setpoint_hz: float, zenoh: bool, log_dir: Path) -> dict:
    base = free_udp_base(2 * vehicles + 2)
    socks = []
    sel = selectors.DefaultSelector()
    for i in range(vehicles):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", base + i))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, i)
        socks.append(s)
    args = [
        "--vehicles", str(vehicles), "--fleet", f"bench{base}",
        "--agent-port-base", str(base), "--plant-port-base", str(base + vehicles),
        "--gcs-port", "0", "--telemetry-hz", str(telemetry_hz), "--status-interval-s", "0",
        "--log-level", "WARNING",
    ]
    if not zenoh:
        args.append("--no-zenoh")
    plant = PlantProcess(args, log_dir / f"plant_{vehicles}.log")
    counts = np.zeros(vehicles, dtype=np.int64)
    setpoints = []
    if setpoint_hz > 0:
        for i in range(vehicles):
            p = codec.Packer(255, 190)
            sp = codec.spec("SET_POSITION_TARGET_LOCAL_NED")
            payload = sp.pack({"target_system": i + 1, "target_component": 1, "coordinate_frame": 8, "type_mask": 1479, "vx": 0.0})
            setpoints.append((p, sp, payload, ("127.0.0.1", base + vehicles + i)))
    try:
        # READY is logged at INFO: start at INFO, quiet otherwise.
        plant.args[plant.args.index("--log-level") + 1] = "INFO"
        plant.start()
        pinned = _pin(plant.proc.pid, 0) and _pin(0, 1)
        proc = psutil.Process(plant.proc.pid)
        sp_period = 1.0 / setpoint_hz if setpoint_hz > 0 else None
        next_sp = time.monotonic()

        def pump(until: float, counting: bool) -> None:
            nonlocal next_sp
            while True:
                now = time.monotonic()
                if now >= until:
                    return
                if sp_period is not None and now >= next_sp:
                    for p, sp, payload, dest in setpoints:
                        socks[0].sendto(p.frame(sp.id, sp.crc_extra, payload), dest)
                    next_sp += sp_period
                    if next_sp < now:
                        next_sp = now + sp_period
                wake = min(until, next_sp) if sp_period is not None else until
                for key, _ in sel.select(max(0.0, wake - time.monotonic())):
                    s = socks[key.data]
                    while True:
                        try:
                            data = s.recv(65535)
                        except BlockingIOError:
                            break
                        if counting:
                            counts[key.data] += count_local_position(data)

        pump(time.monotonic() + 2.0, counting=False)  # warm up
        before = plant.status()
        proc.cpu_percent(None)
        cpu_t0 = proc.cpu_times()
        t0 = time.monotonic()
        pump(t0 + seconds, counting=True)
        elapsed = time.monotonic() - t0
        cpu_pct = proc.cpu_percent(None)
        cpu_t1 = proc.cpu_times()
        after = plant.status()
    finally:
        plant.stop()
        for s in socks:
            s.close()
        sel.close()
    rate = counts / elapsed
    ca, cb = after["counters"], before["counters"]
    return {
        "vehicles": vehicles,
        "telemetry_hz": telemetry_hz,
        "setpoint_hz": setpoint_hz,
        "zenoh_truth": zenoh,
        "seconds": round(elapsed, 2),
        "pinned": pinned,
        "plant_cpu_percent": round(cpu_pct, 1),
        "plant_cpu_s_per_s": round(((cpu_t1.user + cpu_t1.system) - (cpu_t0.user + cpu_t0.system)) / elapsed, 3),
        "local_position_hz_min": round(float(rate.min()), 2),
        "local_position_hz_median": round(float(np.median(rate)), 2),
        "local_position_hz_total": round(float(rate.sum()), 1),
        "telemetry_late": ca.get("telemetry_late", 0) - cb.get("telemetry_late", 0),
        "late_steps": ca.get("late_steps", 0) - cb.get("late_steps", 0),
        "steps_per_s": round((after["steps"] - before["steps"]) / elapsed, 1),
        "setpoints_accepted": ca.get("setpoints_accepted", 0) - cb.get("setpoints_accepted", 0),
        "tx_dropped": ca.get("tx_dropped", 0),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm bench plant", description=__doc__.split("\n")[0])
    p.add_argument("--vehicles", default="10,100,250", help="comma-separated fleet sizes")
    p.add_argument("--seconds", type=float, default=10.0, help="measurement window per size")
    p.add_argument("--telemetry-hz", type=float, default=50.0)
    p.add_argument("--setpoint-hz", type=float, default=0.0, help="setpoints per vehicle per second (0: none)")
    p.add_argument("--zenoh", action="store_true", help="also publish truth on Zenoh")
    p.add_argument(
        "--with-load",
        action="store_true",
        help="also run each size with 50 Hz setpoints to every vehicle and truth on Zenoh",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per configuration; write bench/results/plant.json")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        configs = [(args.setpoint_hz, args.zenoh)]
        if args.with_load:
            configs.append((50.0, True))
        for n in (int(v) for v in args.vehicles.split(",")):
            for setpoint_hz, zenoh in configs:
                row = run_one(n, args.seconds, args.telemetry_hz, setpoint_hz, zenoh, Path(tmp))
                rows.append(row)
                emit(row, args.json)
    if args.json:
        write_results("plant", rows, "python -m bench.bench_plant " + " ".join(sys.argv[1:] if argv is None else argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
