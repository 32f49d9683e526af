"""Child processes in their own sessions, stopped as whole process groups.

Every multi-process tool here (the launcher, the benchmarks, the plant's test helper, the tests)
starts children with `start` or a `ProcessGroup` and stops them with `Child.stop` /
`ProcessGroup.stop_all`: SIGCONT (a SIGSTOPped child could not act on the rest) and SIGTERM to
the child's whole group, a grace period, then SIGKILL to the group.

    with ProcessGroup(log_dir) as group:          # logs in log_dir/<name>.log
        plant = group.start("plant", [sys.executable, "-m", "sitl_plant", ...])
        group.start("agent1", [...])
        ...
    # on exit: every child stopped, in reverse start order

The pid-reuse guard: a group is signalled only while its leader is not reaped (`poll()` is
None just before). An unreaped child, even a zombie, holds its pid, so the group id cannot
belong to anyone else; once reaped, the pid may be reused quickly (pid_max 32768 here, and
every thread of a hundred agent processes takes one), and a signal to it could hit a stranger.

Standard library only: the ground floor, importable by every room and executable.
"""

from __future__ import annotations

import os
import signal as _signal
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from swarm.errors import SwarmError

__all__ = ["Child", "ProcessGroup", "ProcessError", "start", "stop_all", "DEFAULT_GRACE_S"]

DEFAULT_GRACE_S = 5.0  # SIGTERM -> SIGKILL
_KILL_WAIT_S = 5.0  # SIGKILL -> reaped


class ProcessError(SwarmError):
    """A child process could not be started or would not die; the message names it."""


class Child:
    """One child process, leader of its own session and process group.

    The Popen verbs a caller needs (`pid`, `returncode`, `poll`, `wait`, `stdout`) plus
    `signal` (to the whole group, guarded) and `stop`."""

    def __init__(self, name: str, popen: subprocess.Popen, log_path: Path | None) -> None:
        self.name = name
        self.popen = popen
        self.log_path = log_path

    def __repr__(self) -> str:
        return f"Child({self.name!r}, pid={self.pid}, returncode={self.returncode})"

    @property
    def argv(self) -> list[str]:
        return list(self.popen.args)  # type: ignore[arg-type]

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.returncode

    @property
    def stdout(self):
        """The child's stdout pipe (start(..., pipe=True)), else None."""
        return self.popen.stdout

    def poll(self) -> int | None:
        return self.popen.poll()

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout_s: float | None = None) -> int:
        """The exit code (negative: the signal that ended it); raises subprocess.TimeoutExpired."""
        return self.popen.wait(timeout_s)

    def signal(self, sig: int) -> bool:
        """Send sig to the child's whole process group; False (nothing sent) once the child is
        reaped: its pid, hence its group id, may belong to another process by now."""
        if self.popen.poll() is not None:
            return False
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            # The group is gone (or, PermissionError, only a zombie leader is left on some
            # kernels): nothing of ours to signal.
            return False
        return True

    def log(self) -> str:
        """What the child wrote to its log file so far ("" without one)."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        return self.log_path.read_text(errors="replace")

    def stop(self, grace_s: float = DEFAULT_GRACE_S) -> int | None:
        """SIGCONT + SIGTERM to the group, SIGKILL after grace_s; returns the exit code."""
        return stop_all([self], grace_s)[self.name]

    def __enter__(self) -> Child:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def start(
    argv: Sequence[str],
    *,
    name: str | None = None,
    log: Path | None = None,
    pipe: bool = False,
    env: Mapping[str, str] | None = None,
    cwd: Path | str | None = None,
) -> Child:
    """Start argv in a new session (its own process group), stdin from /dev/null.

    Output: with `log`, stdout and stderr go to that file (truncated); with `pipe`, to a text
    pipe read through `Child.stdout`; with neither, to this process's own stdout/stderr.
    The environment is this process's, plus PYTHONUNBUFFERED=1 (logs are read while the
    child runs), plus `env`."""
    if log is not None and pipe:
        raise ValueError(f"{name or argv[0]}: a log file or a pipe, not both")
    full_env = dict(os.environ, PYTHONUNBUFFERED="1")
    if env:
        full_env.update(env)
    label = name or Path(argv[0]).name
    out = open(log, "wb") if log is not None else None  # closed below: the child keeps its copy
    try:
        popen = subprocess.Popen(
            list(argv),
            stdout=out if out is not None else (subprocess.PIPE if pipe else None),
            stderr=subprocess.STDOUT if (out is not None or pipe) else None,
            stdin=subprocess.DEVNULL,
            text=pipe,
            env=full_env,
            cwd=cwd,
            start_new_session=True,
        )
    except OSError as exc:
        raise ProcessError(f"{label}: cannot start {list(argv)}: {exc}") from exc
    finally:
        if out is not None:
            out.close()
    _pass_on_niceness(popen.pid)
    return Child(label, popen, Path(log) if log is not None else None)


def _pass_on_niceness(pid: int) -> None:
    """A child in a new session is a new scheduler autogroup (Linux, kernel.sched_autogroup_enabled
    = 1, Debian's default), and an autogroup's own nice is 0: the niceness the child inherits
    then only ranks it against its own session's processes, not against anyone else's. Give
    its autogroup this process's niceness, so that `nice swarm run ...` (or make test's niced
    lane) yields the cores to the rest of the machine as asked."""
    niceness = os.nice(0)
    if niceness <= 0:
        return
    try:
        with open(f"/proc/{pid}/autogroup", "w") as f:
            f.write(str(niceness))
    except OSError:
        pass  # not Linux, no autogroups, or the child is gone already


def stop_all(children: Iterable[Child], grace_s: float = DEFAULT_GRACE_S) -> dict[str, int | None]:
    """Stop children in the order given: SIGCONT + SIGTERM to each group (all at once, so the
    grace runs for all together), SIGKILL to the groups still alive after grace_s, in the same
    order. Returns {name: exit code}, in that order. Raises ProcessError naming the children
    still alive 5 s after their SIGKILL (stuck in the kernel)."""
    order = list(children)
    for child in order:
        if child.signal(_signal.SIGCONT):
            child.signal(_signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    killed = []
    for child in order:
        try:
            child.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.signal(_signal.SIGKILL)
            killed.append(child)
    stuck = []
    kill_deadline = time.monotonic() + _KILL_WAIT_S
    for child in killed:
        try:
            child.wait(max(0.0, kill_deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            stuck.append(child)
    if stuck:
        names = ", ".join(f"{c.name} (pid {c.pid})" for c in stuck)
        raise ProcessError(f"still alive {_KILL_WAIT_S:g} s after SIGKILL: {names}")
    return {child.name: child.returncode for child in order}


class ProcessGroup:
    """The children of one run or test: started with logs in log_dir/<name>.log, stopped
    together in reverse start order (stop_all, or leaving the `with` block)."""

    def __init__(
        self,
        log_dir: Path | None,
        *,
        cwd: Path | str | None = None,
        env: Mapping[str, str] | None = None,
        grace_s: float = DEFAULT_GRACE_S,
    ) -> None:
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.cwd = cwd
        self.env = dict(env or {})
        self.grace_s = grace_s
        self.children: list[Child] = []

    def start(
        self, name: str, argv: Sequence[str], *, env: Mapping[str, str] | None = None, pipe: bool = False
    ) -> Child:
        """Start a child named `name` (its log: log_dir/<name>.log unless pipe or no log_dir)."""
        log = self.log_dir / f"{name}.log" if self.log_dir is not None and not pipe else None
        child = start(argv, name=name, log=log, pipe=pipe, env={**self.env, **(env or {})}, cwd=self.cwd)
        self.children.append(child)
        return child

    def __getitem__(self, name: str) -> Child:
        """The latest child started under that name."""
        for child in reversed(self.children):
            if child.name == name:
                return child
        raise KeyError(f"no child named {name!r} (started: {[c.name for c in self.children]})")

    def log(self, name: str) -> str:
        """The log of the child named `name` so far ("" before it starts)."""
        if self.log_dir is None:
            return ""
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, child: Child, grace_s: float | None = None) -> int | None:
        """Stop one child (CONT, TERM, grace, KILL); returns its exit code."""
        return child.stop(self.grace_s if grace_s is None else grace_s)

    def stop_all(self, grace_s: float | None = None) -> dict[str, int | None]:
        """Stop every child, in reverse start order; returns {name: exit code}."""
        return stop_all(reversed(self.children), self.grace_s if grace_s is None else grace_s)

    def close(self) -> None:
        self.stop_all()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
