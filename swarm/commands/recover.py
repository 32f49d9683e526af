"""`swarm recover FILE [-o OUT]`: a truncated MCAP (killed writer) rewritten as a valid one.

The front-end of swarm.recording.recover.recover: everything complete in FILE is written
again into OUT (default <stem>.recovered.mcap; OUT may be FILE itself).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.recording.recover import recover

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm recover", description=__doc__.split("\n")[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("-o", "--out", type=Path, help="default: <stem>.recovered.mcap")
    return parser


def main(argv: list[str]) -> int:
    """`swarm recover FILE [-o OUT]`"""
    args = build_parser().parse_args(argv)
    result = recover(args.file, args.out)
    print(result.text(), flush=True)
    return 0
