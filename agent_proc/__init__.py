"""The per-agent process: `run(AgentOptions) -> int` (agent_proc.process) is its typed entry;
`swarm-agent` / `python -m agent_proc` (agent_proc.__main__) only parses the command line.

The names are loaded on first use, so the agent's two entry points (`python -m agent_proc` and
`swarm-agent`, i.e. `main` here) set the agent's environment (AGENT_ENVIRONMENT) before numpy,
zenoh or pymavlink are imported. Importing agent_proc or agent_proc.__main__ changes nothing in
the importer's environment: a test or launcher that imports them for their parser must not hand
the agent's one-worker Zenoh runtime to every process it starts next (a router on that runtime
stalls the whole fleet when one client is blackholed: tests/test_router_stall.py)."""

import os
import sys
from typing import Any

__all__ = ["AGENT_ENVIRONMENT", "AgentOptions", "main", "run", "set_agent_environment"]

# Read once, when numpy and pymavlink are first imported and when the first Zenoh session opens:
# one OpenBLAS thread (the agent's vectors have 2-3 elements), few Zenoh worker threads (an agent
# has a handful of keys: acc and net handed over to app) and pymavlink's `common` dialect (all
# the link uses) instead of the `all` dialect mavutil loads by default. The environment still wins.
# TX has a worker of its own and RX two: closing a transport whose peer vanished without a FIN
# (out of radio range, a cut cable) flushes into the dead socket for seconds, and it holds the
# worker it runs on, so nothing else on that runtime moved, keep-alives included. With this
# runtime in a router (tests/router_stall.py --router-env ZENOH_RUNTIME=..., 2026-12-22):
#   TX and RX handed over to app (the first value): 2.52 s routing nothing, 3 of 3 trials;
#   TX on its own worker, RX handed over: 2.5-5 s in 3 of 4 trials (it had passed 2 of 2 before);
#   TX and RX on one worker each (net too): 2.4-5 s in 5 of 6;
#   TX on its own, RX on two workers (this value): 0.06-0.09 s in 7 of 7, as on Zenoh's defaults.
AGENT_ENVIRONMENT = {
    "OPENBLAS_NUM_THREADS": "1",
    "ZENOH_RUNTIME": "(app:(worker_threads:1),acc:(handover:app),tx:(worker_threads:1),"
    "rx:(worker_threads:2),net:(handover:app))",
    "MAVLINK_DIALECT": "common",
}


def set_agent_environment() -> None:
    """The agent's environment, for this process only (setdefault: what is set already wins).

    And hashlib without OpenSSL: pymavlink's dialect imports hashlib, whose _hashlib maps
    libcrypto (3.4 MB of an agent's RSS, issue 14) for the one hash an agent computes, the
    sha256 of MAVLink 2 signing, which CPython has built in (hashlib falls back to _sha256)."""
    for name, value in AGENT_ENVIRONMENT.items():
        os.environ.setdefault(name, value)
    if "_hashlib" not in sys.modules:
        sys.modules["_hashlib"] = None  # type: ignore[assignment]  # import _hashlib: ImportError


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
