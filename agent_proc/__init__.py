"""The per-agent process: `run(AgentOptions) -> int` (agent_proc.process) is its typed entry;
`swarm-agent` / `python -m agent_proc` (agent_proc.__main__) only parses the command line.

The names are loaded on first use, so the agent's two entry points (`python -m agent_proc` and
`swarm-agent`, i.e. `main` here) set the agent's environment (AGENT_ENVIRONMENT) before numpy,
zenoh or pymavlink are imported. Importing agent_proc or agent_proc.__main__ changes nothing in
the importer's environment: a test or launcher that imports them for their parser must not hand
the agent's one-worker Zenoh runtime to every process it starts next (a router on that runtime
stalls the whole fleet when one client is blackholed: tests/test_router_stall.py)."""

import os
from typing import Any

__all__ = ["AGENT_ENVIRONMENT", "AgentOptions", "main", "run", "set_agent_environment"]

# Read once, when numpy and pymavlink are first imported and when the first Zenoh session opens:
# one OpenBLAS thread (the agent's vectors have 2-3 elements), Zenoh's default runtime written
# out (so that a ZENOH_RUNTIME leaked from a parent cannot shrink it) and pymavlink's `common`
# dialect (all the link uses) instead of the `all` dialect mavutil loads by default. The
# environment still wins. No runtime is handed over to another: closing a transport whose peer
# vanished without a FIN (out of radio range, a cut cable) flushes into the dead socket for
# seconds and holds the worker it runs on, so nothing else on that runtime moved, keep-alives
# included. With the runtime in a router (tests/router_stall.py --burners 2 --router-env
# ZENOH_RUNTIME=..., 2026-12-22), trials in which the healthy clients' states stopped 2.5 s:
#   TX and RX handed over to app (the first value): 3 of 3;
#   TX on its own worker, RX handed over: 3 of 4;
#   TX and RX on one worker each (net too): 5 of 6;
#   TX on one worker, RX on two, acc and net handed over to app: 0 of 7 at first, then 3 of 6
#   (and the S8 rehearsal's test_router_stall[agent]) alternating with
#   Zenoh's defaults (this value): 0 of 6 (0.04 s gaps).
AGENT_ENVIRONMENT = {
    "OPENBLAS_NUM_THREADS": "1",
    "ZENOH_RUNTIME": "(app:(worker_threads:1),acc:(worker_threads:1),tx:(worker_threads:1),"
    "rx:(worker_threads:2),net:(worker_threads:1))",
    "MAVLINK_DIALECT": "common",
}


def set_agent_environment() -> None:
    """The agent's environment, for this process only (setdefault: what is set already wins)."""
    for name, value in AGENT_ENVIRONMENT.items():
        os.environ.setdefault(name, value)


def main(argv: list[str] | None = None) -> int:
    """`swarm-agent`: the agent's environment, then agent_proc.__main__.main."""
    set_agent_environment()
    from agent_proc.__main__ import main as cli_main

    return cli_main(argv)


def __getattr__(name: str) -> Any:
    if name == "AgentOptions":
        from agent_proc.agent import AgentOptions

        return AgentOptions
    if name == "run":
        from agent_proc.process import run

        return run
    raise AttributeError(f"module 'agent_proc' has no attribute {name!r}")
