"""The router-stall reproduction: does one blackholed client stall a router's whole fleet?

A router host and client hosts in network namespaces (tests/netns.py), each client a
tests/stall_peer.py (states at 50 Hz, the agents' status at 5 Hz, commands acknowledged) and a
commander host sending a fleet command every 0.5 s. After a warm-up one client is taken out:
  cut        its cable pulled at the switch: its TCP peer vanishes without FIN or RST (a drone
             out of radio range);
  kill       cut, then SIGKILL (the FIN is lost with the cable: a container killed with its
             network namespace); killns: SIGKILL and its veth deleted at once;
  partition  as tests/test_netns.py: cut 3 s, restore, 5 s later cut again;
  sigkill    SIGKILL alone (the kernel closes its sockets); sigstop: frozen, TCP still up.
The longest gap in the states the healthy clients receive from each other after the cut is the
measure (a healthy fleet: ~20-50 ms at 50 Hz), with the time until the router dropped the dead
client's liveliness token, commands the healthy agents did not ack, slow puts, and how long
each process took to stop on SIGTERM.

    flock /tmp/swarm-heavy.lock python tests/router_stall.py [--trials 3] [--mode cut]
        [--burners 2] [--peer-arg=--status-hz=50 --peer-arg=--status-bytes=30000] [--probe]

tests/test_router_stall.py runs `run_trial`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from netns import Topology  # noqa: E402
from support import PY, REPO, Procs, new_fleet, wait_for  # noqa: E402

from agent_proc import AGENT_ENVIRONMENT  # noqa: E402

# The agents' own runtime (agent_proc.AGENT_ENVIRONMENT): one Zenoh worker thread.
AGENT_RUNTIME = AGENT_ENVIRONMENT["ZENOH_RUNTIME"]
NS = 1_000_000_000
_ROUTER = (
    "import sys, zenoh; zenoh.init_log_from_env_or('error');"
    " from swarm.commands.router import main; sys.exit(main(sys.argv[1:]))"
)


@dataclass
class Trial:
    mode: str
    clients: int
    victim: int
    burners: int
    cut_s: float
    state_gap_s: float = 0.0  # longest gap of one healthy client's states at another, blackout
    silent_s: float = 0.0  # longest time a healthy client received no state from anyone
    status_gap_s: float = 0.0
    warm_state_gap_s: float = 0.0  # the same as state_gap_s before the blackout
    slow_puts: list = field(default_factory=list)  # healthy clients' puts over 50 ms, blackout
    max_period_s: float = 0.0  # healthy clients' longest loop period (whole run)
    commands: int = 0  # commands sent during the blackout
    commands_missing: list = field(default_factory=list)  # healthy agents that did not ack
    warm_commands_missing: list = field(default_factory=list)
    token_drop_s: list = field(default_factory=list)  # cut -> the victim's token gone, per healthy client
    stop_codes: dict = field(default_factory=dict)
    stop_s: dict = field(default_factory=dict)
    router_errors: list = field(default_factory=list)  # the router's zenoh ERROR lines (first 5)
    router_error_count: int = 0


def _longest_gap(times: list[int], start_ns: int, end_ns: int) -> float:
    inside = [t for t in times if start_ns <= t <= end_ns]
    edges = [start_ns, *inside, end_ns]
    return max(b - a for a, b in zip(edges, edges[1:], strict=False)) / NS


def _burn(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([PY, "-c", "while True: pass"]) for _ in range(n)]


def run_trial(
    work: Path,
    *,
    mode: str = "cut",
    clients: int = 4,
    victim: int = 2,
    warm_s: float = 3.0,
    cut_s: float = 6.0,
    burners: int = 0,
    port: int = 7447,
    router_env: dict[str, str] | None = None,
    peer_args: tuple[str, ...] = (),
    probe: bool = False,
) -> Trial:
    """One run: warm-up, blackout of `victim` for cut_s, then SIGTERM to everyone (timed)."""
    work.mkdir(parents=True, exist_ok=True)
    fleet = new_fleet("stall")
    ids = list(range(1, clients + 1))
    healthy = [i for i in ids if i != victim]
    services = ["router", "ground", *(f"c{i}" for i in ids)]
    trial = Trial(mode=mode, clients=clients, victim=victim, burners=burners, cut_s=cut_s)
    burning: list[subprocess.Popen] = []
    with Topology(services) as topo, Procs(work) as procs:
        topo.write_hosts()
        connect = ["--zenoh-mode", "client", "--connect", f"tcp/{topo['router'].address}:{port}"]
        renv = {"RUST_LOG": "error", **(router_env or {})}
        router = procs.start(
            "router",
            topo["router"].wrap(["env", *(f"{k}={v}" for k, v in renv.items()), PY, "-c", _ROUTER,
                                 "--listen", f"tcp/0.0.0.0:{port}", "--no-scouting"]),
        )
        wait_for(lambda: "listening on" in procs.log("router"), 60, "the router")
        peers = {}
        for i in ["ground", *ids]:
            host = "ground" if i == "ground" else f"c{i}"
            argv = [PY, str(REPO / "tests" / "stall_peer.py"), fleet, "0" if i == "ground" else str(i),
                    str(work / f"{host}.json"), *peer_args, *connect]
            if i == "ground":
                argv.append("--commander")
            peers[i] = procs.start(host, topo[host].wrap(["env", f"ZENOH_RUNTIME={AGENT_RUNTIME}", *argv]))
        for i, child in peers.items():
            name = "ground" if i == "ground" else f"c{i}"
            wait_for(lambda c=child, n=name: "ready" in procs.log(n) or c.poll() is not None, 60, name)
            assert peers[i].poll() is None, procs.log(name)
        try:
            burning = _burn(burners)
            time.sleep(warm_s)
            cut_ns = time.time_ns()
            if mode == "sigkill":  # no blackout: the kernel closes its sockets (FIN/RST)
                peers[victim].signal(9)
            elif mode == "sigstop":  # frozen: TCP stays up, nothing is read (a zero window)
                peers[victim].signal(signal.SIGSTOP)
            elif mode == "killns":
                peers[victim].signal(9)
            else:
                topo.cut(f"c{victim}")
            if mode == "partition":  # as tests/test_netns.py: 3 s cut, restore, then cut again
                time.sleep(3.0)
                topo.restore(f"c{victim}")
                time.sleep(5.0)
                topo.cut(f"c{victim}")
            if mode == "kill":
                peers[victim].signal(9)
            if mode == "killns":  # the container's namespace goes with it
                subprocess.run(["ip", "-n", topo.hub, "link", "del", topo.port(f"c{victim}")], check=False)
            if probe:  # the router's TCP send queues 2 s into the blackout
                time.sleep(2.0)
                out = subprocess.run(["ip", "netns", "exec", topo["router"].netns, "ss", "-tnm"],
                                     capture_output=True, text=True).stdout
                (work / "ss.txt").write_text(out)
            time.sleep(max(0.0, cut_s + (8.0 if mode == "partition" else 0.0) - (time.time_ns() - cut_ns) / NS))
            end_ns = time.time_ns()
        finally:
            for b in burning:
                b.kill()
            for b in burning:
                b.wait()
        # SIGTERM to every client at once; each one's exit is timed (a hung close shows here).
        order = {("ground" if i == "ground" else f"c{i}"): peers[i]
                 for i in ["ground", *healthy] + ([victim] if mode in ("cut", "partition", "sigstop") else [])}
        stopped = time.monotonic()
        for child in order.values():
            child.signal(signal.SIGTERM)
        while time.monotonic() - stopped < 12 and any(c.poll() is None for c in order.values()):
            for name, child in order.items():
                if name not in trial.stop_s and child.poll() is not None:
                    trial.stop_s[name] = round(time.monotonic() - stopped, 2)
            time.sleep(0.05)
        for name, child in order.items():
            trial.stop_s.setdefault(name, round(time.monotonic() - stopped, 2))
            trial.stop_codes[name] = procs.stop(child, grace_s=0.5)
        started = time.monotonic()
        trial.stop_codes["router"] = procs.stop(router, grace_s=15)
        trial.stop_s["router"] = round(time.monotonic() - started, 2)
        errors = [line for line in procs.log("router").splitlines() if "ERROR" in line]
        trial.router_error_count = len(errors)
        trial.router_errors = errors[:5]
    results = {i: json.loads((work / f"c{i}.json").read_text()) for i in healthy if (work / f"c{i}.json").exists()}
    ground = json.loads((work / "ground.json").read_text()) if (work / "ground.json").exists() else {"commands": []}
    warm_ns = cut_ns - int(warm_s * 0.6 * NS)
    for r, res in results.items():
        left = [t for ident, up, t in res.get("alive_events", []) if ident == str(victim) and not up and t >= cut_ns]
        trial.token_drop_s.append(round((left[0] - cut_ns) / NS, 2) if left else None)
        trial.max_period_s = max(trial.max_period_s, res["max_period_s"])
        trial.slow_puts += [dict(p, at=r, t_s=round((p["t_ns"] - cut_ns) / NS, 2)) for p in res["slow_puts"]
                            if p["t_ns"] >= cut_ns]
        every = []
        for s in healthy:
            if s == r:
                continue
            states = res["recv"]["state"].get(str(s), [])
            every += states
            trial.state_gap_s = max(trial.state_gap_s, _longest_gap(states, cut_ns, end_ns))
            trial.warm_state_gap_s = max(trial.warm_state_gap_s, _longest_gap(states, warm_ns, cut_ns))
            status = res["recv"]["status"].get(str(s), [])
            trial.status_gap_s = max(trial.status_gap_s, _longest_gap(status, cut_ns, end_ns))
        trial.silent_s = max(trial.silent_s, _longest_gap(sorted(every), cut_ns, end_ns))
    for r in healthy:
        if r not in results:  # a healthy client that wrote nothing was stuck to the end
            trial.state_gap_s = trial.silent_s = max(trial.state_gap_s, cut_s)
    for c in ground["commands"]:
        missing = sorted(set(c["expect"]) - set(c["acked"]) - {victim})
        if c["t_ns"] >= cut_ns:
            trial.commands += 1
            if missing:
                trial.commands_missing.append({"t_s": round((c["t_ns"] - cut_ns) / NS, 2), "missing": missing})
        elif c["t_ns"] >= warm_ns and missing:
            trial.warm_commands_missing.append(missing)
    for k in ("state_gap_s", "silent_s", "status_gap_s", "warm_state_gap_s"):
        setattr(trial, k, round(getattr(trial, k), 3))
    return trial


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="router_stall.py", description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--mode", choices=("cut", "kill", "killns", "sigkill", "partition", "sigstop"), default="cut")
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--burners", type=int, default=0)
    parser.add_argument("--cut-s", type=float, default=6.0)
    parser.add_argument("--work", type=Path, default=Path("/tmp/router_stall"))
    parser.add_argument("--router-env", action="append", default=[], metavar="K=V")
    parser.add_argument("--peer-arg", action="append", default=[], help="passed to stall_peer.py")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--probe", action="store_true", help="ss -tnm in the router 2 s into the cut")
    args = parser.parse_args(argv)
    router_env = dict(kv.split("=", 1) for kv in args.router_env)
    trials = []
    for n in range(args.trials):
        t = run_trial(args.work / f"{os.getpid()}-{n}", mode=args.mode, clients=args.clients, burners=args.burners,
                      cut_s=args.cut_s, router_env=router_env, peer_args=tuple(args.peer_arg), probe=args.probe)
        trials.append(t)
        if args.json:
            print(json.dumps(asdict(t)), flush=True)
        else:
            print(f"trial {n}: state gap {t.state_gap_s:.2f} s (warm {t.warm_state_gap_s:.2f}), silent"
                  f" {t.silent_s:.2f} s, status gap {t.status_gap_s:.2f} s, slow puts {len(t.slow_puts)}"
                  f" (max {max([p['s'] for p in t.slow_puts], default=0):.2f} s), commands {t.commands}"
                  f" missing {len(t.commands_missing)}, stop {t.stop_codes} {t.stop_s},"
                  f" token gone {t.token_drop_s}, router errors {t.router_error_count} {t.router_errors[:1]}", flush=True)
    gaps = [t.state_gap_s for t in trials]
    print(f"median state gap {statistics.median(gaps):.2f} s over {len(gaps)} trials: {gaps}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
