"""`swarm <subcommand> ...`: one command, subcommands dispatched lazily to their modules.

Each module owns its argument parser in `main(argv) -> int`, so `swarm design --help` costs
only the import of the design code.
"""

from __future__ import annotations

import importlib
import os
import sys

__all__ = ["main", "SUBCOMMANDS"]

SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": ("swarm.commands.run", "main_demo", "the paper's scenario, multi-process, embedded Zenoh"),
    "run": ("swarm.commands.run", "main", "plant + n agents + ground station + recorder"),
    "sim": ("swarm.commands.sim", "main", "one-process vectorized simulation, same law, same outputs"),
    "design": ("swarm.commands.design", "main", "validate a scenario and print the design"),
    "record": ("swarm.commands.record", "main", "record swarm/<fleet>/** to MCAP"),
    "replay": ("swarm.commands.replay", "main", "republish an MCAP onto Zenoh (or --verify it)"),
    "view": ("swarm.commands.view", "main", "watch a fleet live in Foxglove (WebSocket server)"),
    "report": ("swarm.commands.report", "main", "metrics of a run (report.json)"),
    "plot": ("swarm.commands.plot", "main", "the paper's figure for a run"),
    "recover": ("swarm.commands.recover", "main", "rewrite a truncated MCAP into a valid one"),
    "router": ("swarm.commands.router", "main", "a Zenoh router for multi-host runs"),
    "security": ("swarm.commands.security", "main", "write a fleet's Zenoh ACL configs or MAVLink keys"),
    "bench": ("bench.cli", "main", "benchmarks (results under bench/results/)"),
}


def _usage() -> str:
    lines = ["usage: swarm <command> [options]", "", "commands:"]
    for name, (_mod, _fn, text) in SUBCOMMANDS.items():
        lines.append(f"  {name:<9} {text}")
    lines.append("")
    lines.append("swarm <command> --help for the options of a command")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"swarm: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name, _ = SUBCOMMANDS[name]
    func = getattr(importlib.import_module(module_name), func_name)
    from swarm.errors import SwarmError

    try:
        return int(func(rest) or 0)
    except SwarmError as exc:
        print(f"swarm {name}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `swarm report run.mcap | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
