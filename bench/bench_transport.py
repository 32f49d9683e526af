"""State-message transport between processes: one-way latency and CPU per message.

N publishers (spread over a few publisher processes) send AgentState at 50 Hz each; this
process subscribes to all of them and measures stamp -> receive latency (same wall clock) and
its own CPU time per received message. Also the raw round-trip floors (Zenoh put/echo and a
MAVLink UDP echo) between two processes.

    python -m bench.bench_transport [--publishers 4,25,100] [--seconds 10] [--json]
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import subprocess
import sys
import threading
import time

from bench.common import emit, percentiles, write_results
from swarm.messages import AgentState, decode
from swarm.net import keys, transport

_PUB_CODE = r"""
import sys, time, threading, signal
sys.setswitchinterval(0.0005)
from swarm.net import keys, transport
from swarm.messages import AgentState
fleet, first, count, rate = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with transport.open_session() as s:
    pubs = [transport.StatePublisher(s, keys.agent_state(fleet, i)) for i in range(first, first + count)]
    print("ready", flush=True)
    period = 1.0 / rate
    nxt = time.monotonic()
    seq = 0
    while not stop.is_set():
        for k, pub in enumerate(pubs):
            pub.put(AgentState(agent_id=first + k, seq=seq, stamp_ns=time.time_ns(), lat_deg=52.0,
                               lon_deg=6.0, alt_m=10.0, velocity_ned_m_s=[0.0, 0.0, 0.0], yaw_rad=0.0))
        seq += 1
        nxt += period
        stop.wait(max(0.0, nxt - time.monotonic()))
"""


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def bench_fanin(publishers: int, seconds: float, rate_hz: float = 50.0) -> dict:
    fleet = f"bench{os.getpid()}_{publishers}"
    n_procs = min(publishers, 4)
    per = [publishers // n_procs + (1 if i < publishers % n_procs else 0) for i in range(n_procs)]
    lat_ms: list[float] = []
    received = [0]
    lock = threading.Lock()

    def on_sample(sample) -> None:
        now = time.time_ns()
        msg = decode(sample.payload.to_bytes(), AgentState)
        with lock:
            lat_ms.append((now - msg.stamp_ns) / 1e6)
            received[0] += 1

    children = []
    with transport.open_session() as session:
        sub = session.declare_subscriber(keys.all_agent_states(fleet), on_sample)
        first = 1
        for count in per:
            children.append(
                subprocess.Popen(
                    [sys.executable, "-c", _PUB_CODE, fleet, str(first), str(count), str(rate_hz)],
                    stdout=subprocess.PIPE,
                )
            )
            first += count
        try:
            for child in children:
                child.stdout.readline()
            time.sleep(2.0)  # discovery and warm-up
            with lock:
                lat_ms.clear()
                received[0] = 0
            cpu0, t0 = _cpu_s(), time.monotonic()
            time.sleep(seconds)
            cpu1, t1 = _cpu_s(), time.monotonic()
            with lock:
                got, lats = received[0], list(lat_ms)
        finally:
            for child in children:
                child.terminate()
            for child in children:
                child.wait(10)
            sub.undeclare()
    expected = publishers * rate_hz * (t1 - t0)
    return {
        "benchmark": "state_fanin",
        "publishers": publishers,
        "rate_hz": rate_hz,
        "messages": got,
        "delivery_ratio": got / expected if expected else 0.0,
        "latency_ms": percentiles(lats),
        "subscriber_cpu_us_per_msg": 1e6 * (cpu1 - cpu0) / max(got, 1),
        "subscriber_cpu_percent": 100.0 * (cpu1 - cpu0) / (t1 - t0),
    }


_ECHO_ZENOH = r"""
import sys, threading, signal
from swarm.net import keys, transport
root = keys.fleet_root(sys.argv[1])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with transport.open_session() as s:
    pub = s.declare_publisher(f"{root}/bench/pong")
    sub = s.declare_subscriber(f"{root}/bench/ping", lambda smp: pub.put(smp.payload))
    print("ready", flush=True)
    stop.wait()
"""

_ECHO_UDP = r"""
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, addr = s.recvfrom(2048)
    s.sendto(data, addr)
"""


def bench_floor(rounds: int = 500) -> list[dict]:
    from swarm.mavlink import codec

    rows = []
    fleet = f"floor{os.getpid()}"
    echo = subprocess.Popen([sys.executable, "-c", _ECHO_ZENOH, fleet], stdout=subprocess.PIPE)
    try:
        echo.stdout.readline()
        got = threading.Event()
        with transport.open_session() as s:
            root = keys.fleet_root(fleet)
            sub = s.declare_subscriber(f"{root}/bench/pong", lambda _smp: got.set())
            pub = s.declare_publisher(f"{root}/bench/ping")
            time.sleep(1.0)
            rtts = []
            for _ in range(rounds):
                got.clear()
                t0 = time.perf_counter_ns()
                pub.put(b"x" * 200)
                if got.wait(1.0):
                    rtts.append((time.perf_counter_ns() - t0) / 1e6)
                time.sleep(0.002)
            sub.undeclare()
        rows.append({"benchmark": "floor_zenoh_rtt", "rounds": len(rtts), "rtt_ms": percentiles(rtts)})
    finally:
        echo.terminate()
        echo.wait(10)
    udp = subprocess.Popen([sys.executable, "-c", _ECHO_UDP], stdout=subprocess.PIPE)
    try:
        port = int(udp.stdout.readline())
        # A body-frame velocity setpoint, as an agent sends it (MAV_FRAME_BODY_NED, velocity mask).
        packet = codec.Packer(255, 0).message(
            "SET_POSITION_TARGET_LOCAL_NED", target_system=1, target_component=1,
            coordinate_frame=8, type_mask=1479, vx=1.0,
        )
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.settimeout(1.0)
        rtts = []
        for _ in range(rounds):
            t0 = time.perf_counter_ns()
            sock.sendto(packet, ("127.0.0.1", port))
            try:
                sock.recvfrom(2048)
                rtts.append((time.perf_counter_ns() - t0) / 1e6)
            except TimeoutError:
                pass
            time.sleep(0.002)
        sock.close()
        rows.append({"benchmark": "floor_mavlink_udp_rtt", "rounds": len(rtts), "rtt_ms": percentiles(rtts)})
    finally:
        udp.kill()
        udp.wait(10)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="swarm bench transport", description=__doc__.splitlines()[0])
    parser.add_argument("--publishers", default="4,25,100")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--no-floor", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    sys.setswitchinterval(0.0005)
    rows = []
    for n in [int(x) for x in args.publishers.split(",") if x]:
        row = bench_fanin(n, args.seconds)
        emit(row, args.json)
        rows.append(row)
    if not args.no_floor:
        for row in bench_floor():
            emit(row, args.json)
            rows.append(row)
    cmd = "swarm bench transport " + " ".join(argv if argv is not None else sys.argv[1:])
    path = write_results("transport", rows, cmd.strip())
    if not args.json:
        print(f"results: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
