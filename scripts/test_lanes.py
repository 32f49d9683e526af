"""`make test`: the whole suite in three lanes that run side by side, each a pytest session of its own.

- real-time 1, real-time 2: the slow multi-process tests that run on wall time, split by file so
  that each lane takes about half of their time (REAL_TIME_2 below; the durations printed at the
  end of each lane are the ones to rebalance by). Both run at normal priority.
- real-time 2 ends with the fast tests (`not slow`).
- lockstep: the tests marked `lockstep` (their processes run in lockstep simulated time at
  `--speed max`: load can only slow them, not change what they assert), under `nice`, so the
  real-time lanes get the cores first when both want them; then the container runs
  (tests/test_compose.py, real time, at normal priority), whose preparation runs in the
  background from the start.

The first lane prints as it goes; the others print when they are done. Each lane has its own
--basetemp and its own Zenoh scouting group. The exit code is non-zero when any lane failed, and
the summary names it (the tests' files are then kept, under the --basetemp root it prints)."""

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
sys.path.insert(0, str(REPO))
from swarm.net.session import SCOUTING_ENV  # noqa: E402

# The second real-time lane, by file (2026-12-22: S5's durations; the rest of the real-time
# tests are the first lane's).
REAL_TIME_2 = [
    "tests/test_multihost.py",
    "tests/test_netns.py",
    "tests/test_router_stall.py",
    "tests/test_mavproxy.py",
    "tests/test_ardupilot.py",
    "tests/test_view.py",
    "tests/test_progress.py",
    "tests/test_fault_injection.py",
    "tests/test_ground_fleet.py",
    "tests/test_live_garbage.py",
    "tests/test_bench_smoke.py",
]
# The container runs come last in the lockstep lane, once the lockstep tests are done: in
# 2026-12-22's rehearsals S1-S5 they failed each time they ran beside the lockstep tests on a
# loaded machine (the plant's truth stalled through half the window, a vehicle left OFFBOARD in
# its container). Their preparation (podman, images: ~3 minutes on a fresh machine) runs in
# the background from the start, under nice.
COMPOSE = "tests/test_compose.py"
NICE = 10


@dataclass
class Step:
    args: list[str]
    nice: bool = False
    after_prepare: bool = False  # wait for the background compose preparation first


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
    ignore = [f"--ignore={path}" for path in [*REAL_TIME_2, COMPOSE]]
    return [
        Lane("real-time 1", [Step(["-m", "slow and not lockstep", "--durations=40", *ignore])], live=True),
        Lane("real-time 2", [
            Step(["-m", "slow and not lockstep", "--durations=20", *REAL_TIME_2]),
            Step(["-m", "not slow", "--durations=10"]),
        ]),
        Lane("lockstep", [
            Step(["-m", "slow and lockstep", "--durations=20"], nice=True),
            Step(["-m", "slow", "--durations=5", COMPOSE], after_prepare=True),
        ]),
    ]


def _script(lane: Lane, base: Path) -> str:
    """The lane's pytest sessions one after the other; the shell exits non-zero when any failed
    and says which. The shell leads a process group of its own but stays in our session: a new
    session would be a new scheduler autogroup, inside which `nice` ranks only the lane's own
    processes (swarm.process.start passes a niced parent's niceness on to the autogroups of the
    children it starts)."""
    lines = ["rc=0"]
    if any(step.after_prepare for step in lane.steps):
        prepare = ["nice", "-n", str(NICE), sys.executable, str(REPO / "scripts" / "compose_test.py"),
                   "--prepare", "--out", str(base / "compose-prepare")]
        lines.append(f"{shlex.join(prepare)} > {shlex.quote(str(base / 'compose-prepare.log'))} 2>&1 & prepare=$!")
    for i, step in enumerate(lane.steps):
        if step.after_prepare:
            log = base / "compose-prepare.log"
            lines.append(f'wait $prepare; echo "lane {lane.slug}: compose preparation exit $? (log: {log})"')
        argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                f"--basetemp={base / f'{lane.slug}-{i}'}", *step.args]
        if step.nice:
            argv = ["nice", "-n", str(NICE), *argv]
        lines.append(shlex.join(argv))
        lines.append(f'code=$?; echo "lane {lane.slug}: pytest {shlex.quote(" ".join(step.args[:2]))} exit $code"; '
                     "[ $code -eq 0 ] || rc=1")
    lines.append("exit $rc")
    return "\n".join(lines)


def _scouting_group(index: int) -> str:
    """Each lane's Zenoh peers scout in a multicast group of their own (swarm/net/session.py):
    fleets of different lanes, or of other sessions on the machine, never mesh together. In
    the 2026-12-22 rehearsal S2 an agent of one lane held 28 TCP sessions, among them every
    process of another session's fleet, and whole runs that start a fleet timed out."""
    return f"224.0.0.224:{7950 + (os.getpid() % 10) * 4 + index}"


def main() -> int:
    base = Path(tempfile.mkdtemp(prefix="swarm-lanes-"))
    all_lanes = lanes()
    start = time.monotonic()
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    for index, lane in enumerate(all_lanes):
        out = None
        if not lane.live:
            logs[lane.name] = base / f"{lane.slug}.log"
            out = open(logs[lane.name], "w")  # noqa: SIM115 (the child holds it; closed below)
        procs[lane.name] = subprocess.Popen(
            ["bash", "-c", _script(lane, base)], cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
            process_group=0, env={**os.environ, SCOUTING_ENV: _scouting_group(index)},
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
    if failed:
        print(f"make test: FAILED in lane(s) {', '.join(failed)}; the tests' files are kept in {base}")
        return 1
    shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
