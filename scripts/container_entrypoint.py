"""The image's entry point: wait until every host:port of $SWARM_WAIT_FOR accepts TCP, then exec
the service's command (which then runs as PID 1 and handles SIGTERM itself).

Compose's depends_on only orders the starts: a Zenoh client started before its router is
listening fails at once ("Unable to connect"), so the swarm services wait for tcp/router:7447
here. SIGTERM while waiting exits at once: a Python PID 1 without a handler ignores it, and
`down` would wait out its timeout.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time


def wait_for(targets: list[str], timeout_s: float) -> str:
    """'' once every target accepts a TCP connection, else why not (naming the target)."""
    deadline = time.monotonic() + timeout_s
    for target in targets:
        host, _, port = target.rpartition(":")
        while True:
            try:
                socket.create_connection((host, int(port)), timeout=1.0).close()
                break
            except OSError as exc:
                if time.monotonic() >= deadline:
                    return f"{target} not reachable within {timeout_s:g} s: {exc}"
                time.sleep(0.2)
    return ""


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if not argv:
        print("swarm-entrypoint: no command given", file=sys.stderr)
        return 2
    targets = [t.strip() for t in os.environ.get("SWARM_WAIT_FOR", "").split(",") if t.strip()]
    timeout_s = float(os.environ.get("SWARM_WAIT_TIMEOUT_S", "60"))
    why = wait_for(targets, timeout_s)
    if why:
        print(f"swarm-entrypoint: {why} (SWARM_WAIT_FOR={os.environ['SWARM_WAIT_FOR']})", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.execvp(argv[0], argv)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
