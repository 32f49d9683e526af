"""The image's entry point: wait until every host:port of $SWARM_WAIT_FOR accepts TCP and every
name of $SWARM_WAIT_RESOLVE resolves, then exec the service's command (which then runs as PID 1
and handles SIGTERM itself).

Compose's depends_on only orders the starts: a Zenoh client started before its router is
listening fails at once ("Unable to connect"), so the swarm services wait for tcp/router:7447
here. MAVLink is UDP, where nothing can be waited on but the peer's name: an agent whose
vehicle's name does not resolve yet, or a plant whose agents' names do not, would send into the
void (measured under podman: agents started before the plant got no telemetry for 30-40 s), so
they wait for the names (agents: plant; the plant: agent1..4). SIGTERM while waiting exits at
once: a Python PID 1 without a handler ignores it, and `down` would wait out its timeout.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from collections.abc import Callable


def _wait(targets: list[str], probe: Callable[[str], object], failing: str, timeout_s: float) -> str:
    """'' once probe(target) succeeds for every target, else why not (naming the target)."""
    deadline = time.monotonic() + timeout_s
    for target in targets:
        while True:
            try:
                probe(target)
                break
            except OSError as exc:
                if time.monotonic() >= deadline:
                    return f"{target} {failing} within {timeout_s:g} s: {exc}"
                time.sleep(0.2)
    return ""


def _connect(target: str) -> None:
    host, _, port = target.rpartition(":")
    socket.create_connection((host, int(port)), timeout=1.0).close()


def wait_for(targets: list[str], timeout_s: float) -> str:
    """'' once every host:port accepts a TCP connection, else why not."""
    return _wait(targets, _connect, "not reachable", timeout_s)


def wait_resolve(names: list[str], timeout_s: float) -> str:
    """'' once every name resolves, else which one does not."""
    return _wait(names, lambda name: socket.getaddrinfo(name, None, socket.AF_INET), "does not resolve", timeout_s)


def _list(variable: str) -> list[str]:
    return [t.strip() for t in os.environ.get(variable, "").split(",") if t.strip()]


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if not argv:
        print("swarm-entrypoint: no command given", file=sys.stderr)
        return 2
    timeout_s = float(os.environ.get("SWARM_WAIT_TIMEOUT_S", "60"))
    for variable, wait in (("SWARM_WAIT_FOR", wait_for), ("SWARM_WAIT_RESOLVE", wait_resolve)):
        started = time.monotonic()
        why = wait(_list(variable), timeout_s)
        if why:
            print(f"swarm-entrypoint: {why} ({variable}={os.environ[variable]})", file=sys.stderr)
            return 1
        waited_s = time.monotonic() - started
        if waited_s > 0.5:  # in the container's log: where a slow start went
            print(f"swarm-entrypoint: waited {waited_s:.1f} s for {variable}={os.environ[variable]}",
                  file=sys.stderr, flush=True)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.execvp(argv[0], argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
