"""`swarm plot FILE [-o PNG]`: the paper's figure for a recorded run (swarm.recording.plot)."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.errors import RecordingError
from swarm.recording.plot import plot_run

__all__ = ["main"]


def main(argv: list[str]) -> int:
    """`swarm plot FILE [-o PNG]`"""
    parser = argparse.ArgumentParser(prog="swarm plot", description=__doc__.split("\n")[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("-o", "--out", type=Path, help="default: formation.png beside FILE")
    args = parser.parse_args(argv)
    if not args.file.exists():
        raise RecordingError(f"{args.file}: no such file")
    out = plot_run(args.file, args.out or args.file.with_name("formation.png"))
    print(f"wrote {out}")
    return 0
