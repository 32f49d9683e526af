"""What one agent process costs in a real run (issue 14): CPU, RSS, PSS and threads per agent.

    python scripts/agent_cost.py [--scenario scenarios/paper_square.toml] [--rate 20] [--router]
                                 [--window 15] [--duration 30] [--tree DIR] [--label L] [--keep DIR]

Runs `swarm run` of the scenario at --rate (a copy of the scenario with [agents] rate_hz
replaced) under `nice -n 15`, waits until every agent is running, then reads /proc over --window
wall seconds: CPU (utime + stime of each agent process) per wall second, VmRSS, PSS
(smaps_rollup: shared pages divided among the processes sharing them) and the thread count
mid-window, and per thread the CPU of agent 2. Prints one JSON row (medians over the agents,
the load average, the run's exit code). --tree DIR runs another checkout's code with this
checkout's venv (PYTHONPATH and working directory DIR: `python -m` puts the working directory
first), so two commits can be measured one after the other in the same minutes:

    git worktree add /tmp/base <commit>; python scripts/agent_cost.py --tree /tmp/base --label before
    python scripts/agent_cost.py --label after
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TCK = os.sysconf("SC_CLK_TCK")


def _kind(argv: list[str]) -> str:
    line = " ".join(argv)
    for needle, kind in (("agent_proc", "agent"), ("sitl_plant", "plant"), (" record", "recorder"),
                         ("router", "router"), ("ground", "ground")):
        if needle in line:
            return kind
    return "other"


def _processes(fleet: str) -> dict[int, str]:
    found = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_text().split("\0")
        except OSError:
            continue
        if fleet in argv:
            found[int(pid)] = _kind(argv)
    return found


def _cpu_s(pid: int | str, task: str = "") -> float:
    where = f"/proc/{pid}/task/{task}/stat" if task else f"/proc/{pid}/stat"
    fields = Path(where).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TCK


def _memory(pid: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "Threads:")):
            out[line.split(":")[0]] = int(line.split()[1])
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if line.startswith("Pss:"):
            out["Pss"] = int(line.split()[1])
    return out


def _threads(pid: int) -> dict[str, tuple[str, float]]:
    out = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{task}/stat").read_text()
        except OSError:
            continue
        out[task] = (stat[stat.index("(") + 1 : stat.rindex(")")], _cpu_s(pid, task))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(REPO / "scenarios" / "paper_square.toml"))
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument("--router", action="store_true", help="swarm run --router (clients of one router)")
    ap.add_argument("--window", type=float, default=15.0)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--tree", default=str(REPO), help="the checkout whose code runs (default this one)")
    ap.add_argument("--label", default="")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directory (logs, run.mcap) in DIR")
    args = ap.parse_args(argv)
    tree = Path(args.tree).resolve()
    text = Path(args.scenario).read_text()
    text, n = re.subn(r"(?m)^rate_hz\s*=.*$", f"rate_hz = {args.rate}", text)
    if n != 1:
        sys.exit(f"{args.scenario}: no single [agents] rate_hz line to replace")
    fleet = "cost" + uuid.uuid4().hex[:8]
    with tempfile.TemporaryDirectory(prefix="agent-cost-") as scratch:
        tmp = args.keep or scratch
        Path(tmp).mkdir(parents=True, exist_ok=True)
        scenario = Path(tmp) / "scenario.toml"
        scenario.write_text(text)
        env = dict(os.environ)
        if tree != REPO:
            env["PYTHONPATH"] = str(tree)
        cmd = ["nice", "-n", "15", str(REPO / ".venv" / "bin" / "swarm"), "run", str(scenario),
               "--fleet", fleet, "--out", str(Path(tmp) / "run"), "--duration", str(args.duration)]
        cmd += ["--router"] if args.router else []
        run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env=env, cwd=tree)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(run.stdout or ()), daemon=True)
        reader.start()
        try:
            started = time.monotonic()
            while True:
                agents = sorted(p for p, k in _processes(fleet).items() if k == "agent")
                if agents and any(f"{len(agents)} running" in line for line in lines[-3:]):
                    break
                if run.poll() is not None or time.monotonic() - started > 120:
                    sys.exit(f"the run ended or never ran (exit {run.poll()}):\n{''.join(lines)[-3000:]}")
                time.sleep(0.2)
            time.sleep(2.0)
            procs = _processes(fleet)
            agents = sorted(p for p, k in procs.items() if k == "agent")
            cpu0, threads0, t0 = {p: _cpu_s(p) for p in procs}, _threads(agents[1]), time.monotonic()
            time.sleep(args.window / 2)
            memory = {p: _memory(p) for p in agents}
            time.sleep(args.window / 2)
            cpu1, threads1, t1 = {p: _cpu_s(p) for p in procs}, _threads(agents[1]), time.monotonic()
            load = Path("/proc/loadavg").read_text().split()[:3]
            run.wait()
        finally:
            if run.poll() is None:  # interrupted or failed: stop the run as Ctrl-C would
                run.send_signal(signal.SIGINT)
                run.wait(30)
        reader.join(5)
    wall = t1 - t0
    cpu = [100.0 * (cpu1[p] - cpu0[p]) / wall for p in agents]
    row = {
        "label": args.label, "tree": str(tree), "rate_hz": args.rate, "router": args.router,
        "agents": len(agents), "window_s": round(wall, 1), "load": load,
        "cpu_percent_agent": [round(c, 2) for c in cpu],
        "cpu_percent_agent_median": round(statistics.median(cpu), 2),
        "rss_mb_agent_median": round(statistics.median(memory[p]["VmRSS"] for p in agents) / 1024, 1),
        "pss_mb_agent_median": round(statistics.median(memory[p]["Pss"] for p in agents) / 1024, 1),
        "threads_agent_median": statistics.median(memory[p]["Threads"] for p in agents),
        "agent2_threads_cpu_percent": {
            f"{name} {task}": round(100.0 * (c - threads0.get(task, (name, 0.0))[1]) / wall, 2)
            for task, (name, c) in sorted(threads1.items())
        },
        "others_cpu_percent": {
            f"{k} {p}": round(100.0 * (cpu1[p] - cpu0[p]) / wall, 1) for p, k in procs.items() if k != "agent"
        },
        "exit": run.returncode,
    }
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
