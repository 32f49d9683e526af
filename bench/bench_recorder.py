"""Recorder throughput and file size (not a test).

1. Throughput: a real `swarm record` process subscribes while publisher processes send what
   N agents send (an AgentState and a ControlReport with 3 edges, each at 50 Hz: 100 messages/s
   per agent, states best effort like the agents) for a few seconds, at increasing N. Measured:
   offered and published rates, messages recorded, delivery ratio, gaps by sequence number, the
   recorder's CPU (percent of one core, microseconds per message) and its largest queue depth.
2. Size: MB per agent-minute of state + control at 50 Hz, from those recordings and from a
   direct RunWriter write of one agent-minute (no Zenoh).
3. Writer alone: RunWriter.write messages/s in-process.

    swarm bench recorder [--agents 10,50,100,200] [--seconds 5] [--json]
Writes bench/results/recorder.json.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import psutil

from bench.common import PY, REPO, emit, write_results
from swarm.net import keys
from swarm.process import Child, start, stop_all
from swarm.recording.mcap_io import RunWriter, summarize

AGENTS_PER_PUBLISHER = 50

# One publisher process: agents first..first+count-1, state + control each at `rate` Hz.
_PUB_CODE = r"""
import json, math, signal, sys, threading, time
sys.setswitchinterval(0.0005)
from swarm.net import keys, transport
from swarm.messages import (AgentState, ControlReport, EdgeReport, LoopTiming, NeighbourInput,
                            encode)
fleet, first, count, rate, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with transport.open_session() as s:
    watcher = transport.LivelinessWatcher(s, fleet, "recorder")
    t_end = time.monotonic() + 30
    while not watcher.alive() and time.monotonic() < t_end:
        time.sleep(0.02)
    time.sleep(0.5)
    ids = range(first, first + count)
    states = {i: transport.StatePublisher(s, keys.agent_state(fleet, i)) for i in ids}
    controls = {i: transport.BlockingPublisher(s, keys.agent_control(fleet, i)) for i in ids}
    print("ready", flush=True)
    period = 1.0 / rate
    start = nxt = time.monotonic()
    seq = sent = 0
    while not stop.is_set() and time.monotonic() - start < seconds:
        for j, i in enumerate(ids):
            # Each agent at its own phase of the tick, as independent agent processes are.
            wait = nxt + j * period / count - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            now = time.time_ns()
            x = math.sin(seq * 0.01 + i)
            states[i].put(AgentState(agent_id=i, seq=seq, stamp_ns=now, lat_deg=52.0 + x * 1e-4,
                lon_deg=6.0 + x * 2e-4, alt_m=10.0 + x, velocity_ned_m_s=[x, -x, 0.01 * x],
                yaw_rad=x, position_local_ned_m=[10 * x, 5 * x, -10.0]))
            edges = [EdgeReport(edge=k, neighbour=i + k, role="tail", z_body_m=[x * k, -x, 0.0],
                     measured_m=15.0 + x, desired_m=15.0, error_m=x, mu=0.5 * k) for k in (1, 2, 3)]
            controls[i].put(ControlReport(agent_id=i, seq=seq, stamp_ns=now, t_s=seq * period,
                config_id=1, own_state=NeighbourInput(agent_id=i, seq=seq, stamp_ns=now),
                neighbours=[NeighbourInput(agent_id=i + k, seq=seq, stamp_ns=now) for k in (1, 2, 3)],
                edges=edges, command_body_m_s=[x, x * 0.5, 0.0],
                timing=LoopTiming(period_s=period, jitter_s=1e-4 * x, compute_s=3e-4, data_age_s=2e-3)))
            sent += 2
        seq += 1
        nxt += period
        stop.wait(max(0.0, nxt - time.monotonic()))
    elapsed = time.monotonic() - start
    time.sleep(0.5)
print("SENT " + json.dumps({"sent": sent, "seconds": elapsed}), flush=True)
"""


# The floor: a subscriber that only counts (what Zenoh + the publishers lose without a recorder).
_COUNT_CODE = r"""
import json, signal, sys, threading, time, zenoh
from swarm.net import keys, transport
fleet = sys.argv[1]
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
n = [0]
def on_sample(sample):
    n[0] += 1
with transport.open_session() as s:
    sub = s.declare_subscriber(keys.fleet_all(fleet), on_sample)
    token = transport.declare_alive(s, fleet, "recorder", "counter")
    print("recording (counter)", flush=True)
    stop.wait()
    sub.undeclare()
print(json.dumps({"messages": n[0], "gaps": None, "max_queue": 0, "process_cpu_s": time.process_time()}), flush=True)
"""


def _cpu_s(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def bench_throughput(
    agents: int, seconds: float, rate_hz: float = 50.0, handler: str = "callback"
) -> dict:
    fleet = f"benchrec{os.getpid()}_{agents}"
    tmp = Path(tempfile.mkdtemp(prefix="bench_rec_"))
    out = tmp / "run.mcap"
    rec_log = tmp / "recorder.log"
    if handler == "count":
        argv = [PY, "-c", _COUNT_CODE, fleet]
    else:
        argv = [PY, "-m", "swarm", "record", "--fleet", fleet, "--out", str(out), "--json"]
        argv += ["--handler", handler]
    rec = start(argv, name="recorder", log=rec_log, cwd=REPO)
    pubs: list[Child] = []
    try:
        deadline = time.monotonic() + 30
        while "recording" not in rec.log() and time.monotonic() < deadline:
            time.sleep(0.05)
        rproc = psutil.Process(rec.pid)
        for first in range(1, agents + 1, AGENTS_PER_PUBLISHER):
            count = min(AGENTS_PER_PUBLISHER, agents - first + 1)
            pubs.append(
                start(
                    [PY, "-c", _PUB_CODE, fleet, str(first), str(count), str(rate_hz), str(seconds)],
                    name=f"publisher{first}",
                    pipe=True,
                    cwd=REPO,
                )
            )
        # CPU of the recorder over the publishing window only (from the first "ready" line).
        for p in pubs:
            line = p.stdout.readline()
            if "ready" not in line:
                raise RuntimeError(f"publisher failed: {line}{p.stdout.read()}")
        cpu0, wall0 = _cpu_s(rproc), time.monotonic()
        sent = 0
        pub_seconds = 0.0
        for p in pubs:
            text = p.stdout.read()
            p.wait(60)
            for line in text.splitlines():
                if line.startswith("SENT "):
                    row = json.loads(line[5:])
                    sent += row["sent"]
                    pub_seconds = max(pub_seconds, row["seconds"])
        wall1 = time.monotonic()
        rec.signal(signal.SIGINT)
        rec.wait(120)
        text = rec.log()
        summary = json.loads(text[text.index("{") :])
        # to the recorder's exit, so the backlog it drained after the publishers stopped counts
        cpu1 = summary["process_cpu_s"]
    finally:
        stop_all([*pubs, rec])  # the ones still running: a failure above
    if handler == "count":
        size_b = 0
        recorded = summary["messages"]
    else:
        info = summarize(out)
        size_b = out.stat().st_size
        recorded = sum(c.count for t, c in info.channels.items() if "/viz/" not in t)
    busy_s = cpu1 - cpu0
    agent_minutes = agents * pub_seconds / 60.0
    row = {
        "benchmark": "recorder_throughput",
        "agents": agents,
        "handler": handler,
        "offered_msgs_s": agents * 2 * rate_hz,
        "published_msgs_s": sent / pub_seconds if pub_seconds else 0.0,
        "published": sent,
        "recorded": recorded,
        "delivery_ratio": recorded / sent if sent else 0.0,
        "gaps": summary["gaps"],
        "max_queue": summary["max_queue"],
        "recorder_cpu_percent": 100.0 * busy_s / (wall1 - wall0),
        "recorder_cpu_us_per_msg": 1e6 * busy_s / recorded if recorded else 0.0,
        "file_mb": size_b / 1e6,
        "mb_per_agent_minute": size_b / 1e6 / agent_minutes if agent_minutes else 0.0,
    }
    if handler == "count":
        row["gaps"] = sent - recorded  # no seq tracking: everything not counted is lost
        row["file_mb"] = row["mb_per_agent_minute"] = None
    for path in tmp.iterdir():
        path.unlink()
    tmp.rmdir()
    return row


def _agent_minute_payloads(rate_hz: float = 50.0):
    """One agent-minute of realistic state and control payloads (3 edges)."""
    import math

    from swarm.messages import (
        AgentState,
        ControlReport,
        EdgeReport,
        LoopTiming,
        NeighbourInput,
        encode,
    )

    period = 1.0 / rate_hz
    t0 = time.time_ns()
    for seq in range(int(60 * rate_hz)):
        now = t0 + int(seq * period * 1e9) + (seq * 7919) % 100_000
        x = math.sin(seq * 0.013) * 3.7
        yield keys.agent_state("f", 1), encode(
            AgentState(
                agent_id=1,
                seq=seq,
                stamp_ns=now,
                lat_deg=52.0 + x * 1e-5,
                lon_deg=6.0 + x * 1.7e-5,
                alt_m=10.0 + x * 0.01,
                velocity_ned_m_s=[x, -0.5 * x, 0.01 * x],
                yaw_rad=0.1 * x,
                position_local_ned_m=[10 * x, 5.3 * x, -10.0 + 0.01 * x],
            )
        ), now
        edges = [
            EdgeReport(
                edge=k,
                neighbour=1 + k,
                role="tail" if k % 2 else "head",
                z_body_m=[x * k + 0.123, -x + 1.1 * k, 0.0],
                measured_m=15.0 + x * 0.01 * k,
                desired_m=15.0 + 0.3 * x,
                error_m=x * 0.001 * k,
                mu=0.5 * k * x,
            )
            for k in (1, 2, 3)
        ]
        yield keys.agent_control("f", 1), encode(
            ControlReport(
                agent_id=1,
                seq=seq,
                stamp_ns=now + 1_000_000,
                t_s=seq * period,
                config_id=1,
                own_state=NeighbourInput(agent_id=1, seq=seq, stamp_ns=now),
                neighbours=[NeighbourInput(agent_id=1 + k, seq=seq, stamp_ns=now - k * 3_000_000) for k in (1, 2, 3)],
                edges=edges,
                command_body_m_s=[x * 0.7, x * 0.3, 0.01 * x],
                timing=LoopTiming(period_s=period + 1e-5 * x, jitter_s=1e-5 * x, compute_s=3e-4, data_age_s=2e-3 + 1e-4 * x),
            )
        ), now + 1_000_000


def bench_size_direct() -> dict:
    payloads = list(_agent_minute_payloads())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "minute.mcap"
        with RunWriter(path) as w:
            for key, data, t in payloads:
                w.write(key, data, t + 500_000, t)
        size_b = path.stat().st_size
    raw = sum(len(d) for _, d, _ in payloads)
    return {
        "benchmark": "file_size_per_agent_minute",
        "rate_hz": 50.0,
        "messages": len(payloads),
        "payload_mb": raw / 1e6,
        "file_mb": size_b / 1e6,
        "compression_ratio": raw / size_b,
        "mean_payload_bytes": raw / len(payloads),
    }


def bench_writer(n: int = 100_000) -> dict:
    payloads = list(_agent_minute_payloads())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "w.mcap"
        t0 = time.perf_counter()
        with RunWriter(path) as w:
            for k in range(n):
                key, data, t = payloads[k % len(payloads)]
                w.write(key, data, t + k, t)
        elapsed = time.perf_counter() - t0
        t1 = time.perf_counter()
        read = sum(1 for _ in summarize(path).channels)
        from swarm.recording.mcap_io import iter_messages

        count = sum(1 for _ in iter_messages(path))
        read_s = time.perf_counter() - t1
    return {
        "benchmark": "runwriter_in_process",
        "messages": n,
        "write_msgs_s": n / elapsed,
        "read_msgs_s": count / read_s if read else 0.0,
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="swarm bench recorder", description=__doc__.split("\n")[0])
    parser.add_argument("--agents", default="10,50,100,200", help="comma-separated fleet sizes")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument(
        "--handler",
        default="count,callback",
        help="comma-separated: count (a subscriber that only counts: the floor), callback, fifo",
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = [bench_writer(), bench_size_direct()]
    for row in rows:
        emit(row, args.json)
    for handler in args.handler.split(","):
        for agents in [int(a) for a in args.agents.split(",") if a]:
            row = bench_throughput(agents, args.seconds, handler=handler)
            emit(row, args.json)
            rows.append(row)
    path = write_results(
        "recorder", rows, "swarm bench recorder " + " ".join(argv)
    )
    if not args.json:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
