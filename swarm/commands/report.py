"""`swarm report FILE [--json] [-o report.json]`: the metrics of a recorded run (report.json).

The metrics are swarm.recording.report's; this module only parses the command line, prints
the summary (or the JSON) and writes the file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from swarm.errors import RecordingError
from swarm.recording.report import build_report, format_report

__all__ = ["main"]


def main(argv: list[str]) -> int:
    """`swarm report FILE [--json] [-o report.json] [--settle-tol M]`"""
    parser = argparse.ArgumentParser(prog="swarm report", description=__doc__.split("\n")[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("--json", action="store_true", help="print report.json to stdout")
    parser.add_argument("-o", "--out", type=Path, help="also write the JSON here")
    parser.add_argument("--settle-tol", type=float, help="settling threshold, m")
    args = parser.parse_args(argv)
    if not args.file.exists():
        raise RecordingError(f"{args.file}: no such file")
    rep = build_report(args.file, settle_tol_m=args.settle_tol)
    text = json.dumps(rep, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text if args.json else format_report(rep))
    return 0
