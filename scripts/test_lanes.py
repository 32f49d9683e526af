"""`make test`: the whole suite in three lanes that run side by side, each a pytest session of its own.

- real-time 1, real-time 2: the slow multi-process tests that run on wall time, split by file so
  that each lane takes about half of their time (REAL_TIME_2 below; the durations printed at the
  end of each lane are the ones to rebalance by). Both run at normal priority.
- lockstep: the tests marked `lockstep` (their processes run in lockstep simulated time at
  `--speed max`: load can only slow them, not change what they assert), then the fast tests
  (`not slow`). The lockstep session runs under `nice`, so the real-time lanes get the cores
  first when both want them; the fast session runs at normal priority.

The first lane prints as it goes; the others print when they are done. Each lane has its own
--basetemp. The exit code is non-zero when any lane failed, and the summary names it."""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# The second real-time lane, by file (R5 of 2026-12-22: ~400 s of the ~930 s of real-time tests).
REAL_TIME_2 = [
    "tests/test_compose.py",
    "tests/test_multihost.py",
    "tests/test_netns.py",
    "tests/test_router_stall.py",
    "tests/test_mavproxy.py",
    "tests/test_ardupilot.py",
    "tests/test_view.py",
    "tests/test_progress.py",
    "tests/test_fault_injection.py",
    "tests/test_ground_fleet.py",
]
NICE = 10


@dataclass
class Step:
    args: list[str]
    nice: bool = False


@dataclass
class Lane:
    name: str
    steps: list[Step]
    live: bool = False  # prints as it goes (the others print when done)
    wall_s: float = 0.0

    @property
    def slug(self) -> str:
        return self.name.replace(" ", "-")


def lanes() -> list[Lane]:
    ignore = [f"--ignore={path}" for path in REAL_TIME_2]
    return [
        Lane("real-time 1", [Step(["-m", "slow and not lockstep", "--durations=40", *ignore])], live=True),
        Lane("real-time 2", [Step(["-m", "slow and not lockstep", "--durations=20", *REAL_TIME_2])]),
        Lane("lockstep", [
            Step(["-m", "slow and lockstep", "--durations=20"], nice=True),
            Step(["-m", "not slow", "--durations=10"]),
        ]),
    ]


def _script(lane: Lane, base: Path) -> str:
    """The lane's pytest sessions one after the other; the shell exits non-zero when any failed
    and says which."""
    lines = ["rc=0"]
    for i, step in enumerate(lane.steps):
        argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                f"--basetemp={base / f'{lane.slug}-{i}'}", *step.args]
        if step.nice:
            argv = ["nice", "-n", str(NICE), *argv]
        lines.append(shlex.join(argv))
        lines.append(f'code=$?; echo "lane {lane.slug}: pytest {shlex.quote(" ".join(step.args[:2]))} exit $code"; '
                     "[ $code -eq 0 ] || rc=1")
    lines.append("exit $rc")
    return "\n".join(lines)


def main() -> int:
    base = Path(tempfile.mkdtemp(prefix="swarm-lanes-"))
    all_lanes = lanes()
    start = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    for lane in all_lanes:
        out = None
        if not lane.live:
            logs[lane.name] = base / f"{lane.slug}.log"
            out = open(logs[lane.name], "w")  # noqa: SIM115 (the child holds it; closed below)
        procs[lane.name] = subprocess.Popen(
            ["bash", "-c", _script(lane, base)], cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        if out is not None:
            out.close()
    try:
        while any(lane.wall_s == 0.0 for lane in all_lanes):
            for lane in all_lanes:
                if lane.wall_s == 0.0 and procs[lane.name].poll() is not None:
                    lane.wall_s = time.monotonic() - start
            time.sleep(0.5)
    except KeyboardInterrupt:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in procs.values():
            proc.wait()
        return 130
    for lane in all_lanes:
        if lane.name in logs:
            print(f"\n--- lane '{lane.name}', run beside the first:", flush=True)
            print(logs[lane.name].read_text(errors="replace").rstrip(), flush=True)
    print("\nmake test lanes:")
    failed = [lane.name for lane in all_lanes if procs[lane.name].returncode != 0]
    for lane in all_lanes:
        verdict = "FAILED" if lane.name in failed else "passed"
        print(f"  {lane.name:12s} {verdict}  wall {lane.wall_s:.0f} s")
    print(f"  all lanes: wall {time.monotonic() - start:.0f} s")
    shutil.rmtree(base, ignore_errors=True)
    if failed:
        print(f"make test: FAILED in lane(s) {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
