"""swarm.process with real child processes: logs, CONT -> TERM -> grace -> KILL on the whole
group, reverse order, and the pid-reuse guard."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swarm.process import Child, ProcessError, ProcessGroup, start, stop_all

PY = sys.executable

# A child that prints "ready" once its handlers are set, then sleeps; mode selects its TERM
# handling: "exit" (default action), "ignore", or "stamp" (write the monotonic ns of the
# TERM to the file argv[2], then exit 0).
CHILD = r"""
import os, signal, sys, time
mode = sys.argv[1]
if mode == "ignore":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
elif mode == "stamp":
    def on_term(_s, _f):
        with open(sys.argv[2], "w") as f:
            f.write(str(time.monotonic_ns()))
        os._exit(0)
    signal.signal(signal.SIGTERM, on_term)
elif mode == "grandchild":
    import subprocess
    g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    print("grandchild", g.pid, flush=True)
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""


def _child(group_or_none, name: str, mode: str, *extra: str, tmp: Path) -> Child:
    argv = [PY, "-c", CHILD, mode, *extra]
    if group_or_none is not None:
        child = group_or_none.start(name, argv)
    else:
        child = start(argv, name=name, log=tmp / f"{name}.log")
    _wait(lambda: "ready" in child.log(), 20, f"{name} ready")
    return child


def _wait(cond, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _state(pid: int) -> str | None:
    """The kernel's state letter of pid (R, S, T, Z...), None when there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    return text[text.rindex(")") + 2]


def test_output_lands_in_the_log_file_and_the_child_leads_its_own_session(tmp_path: Path):
    child = start([PY, "-c", "import os, sys; print('out', os.getsid(0)); print('err', file=sys.stderr)"],
                  name="hello", log=tmp_path / "hello.log")
    assert child.wait(20) == 0
    text = (tmp_path / "hello.log").read_text()
    assert f"out {child.pid}" in text and "err" in text  # its session id is its own pid
    assert child.log() == text and child.name == "hello" and child.returncode == 0


def test_pipe_mode_and_extra_environment(tmp_path: Path):
    child = start([PY, "-c", "import os; print(os.environ['X_SWARM'], os.environ['PYTHONUNBUFFERED'])"],
                  pipe=True, env={"X_SWARM": "42"})
    assert child.stdout.read().split() == ["42", "1"]
    assert child.wait(20) == 0
    with pytest.raises(ValueError, match="not both"):
        start([PY, "-c", "pass"], log=tmp_path / "x.log", pipe=True)


def test_a_child_that_ignores_term_is_killed_after_the_grace(tmp_path: Path):
    child = _child(None, "stubborn", "ignore", tmp=tmp_path)
    t0 = time.monotonic()
    code = child.stop(grace_s=0.6)
    elapsed = time.monotonic() - t0
    assert code == -signal.SIGKILL
    assert 0.6 <= elapsed < 5.0


def test_a_stopped_child_is_continued_and_terminated(tmp_path: Path):
    child = _child(None, "frozen", "exit", tmp=tmp_path)
    assert child.signal(signal.SIGSTOP)
    _wait(lambda: _state(child.pid) == "T", 10, "the child stopped")
    t0 = time.monotonic()
    assert child.stop(grace_s=10.0) == -signal.SIGTERM  # TERM acted on, no KILL needed
    assert time.monotonic() - t0 < 5.0


def test_the_whole_group_is_stopped(tmp_path: Path):
    child = _child(None, "parent", "grandchild", tmp=tmp_path)
    grandchild = int(child.log().split("grandchild ")[1].split()[0])
    assert os.getpgid(grandchild) == child.pid
    assert child.stop(grace_s=5.0) == -signal.SIGTERM
    # the grandchild got the TERM too (reparented to init, which reaps it)
    _wait(lambda: _state(grandchild) in (None, "Z"), 10, "the grandchild gone")


# A child that blocks TERM and watches its own shared-pending signals: once its group's TERM is
# pending it records which of the pids in the file argv[1] have theirs pending too, then waits
# for every result file in argv[2:] before exiting 0. Nothing consumes a TERM, so "pending"
# means "already sent".
ORDER_CHILD = r"""
import os, signal, sys, time
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
bit = 1 << (signal.SIGTERM - 1)
def term_pending(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("ShdPnd:"):
            return bool(int(line.split()[1], 16) & bit)
    return False
print("ready", flush=True)
me, results = sys.argv[2], sys.argv[3:]
while not term_pending(os.getpid()):
    time.sleep(0.001)
pids = dict(line.split() for line in open(sys.argv[1]))
seen = sorted(name for name, pid in pids.items() if name != me and term_pending(int(pid)))
with open(f"{results[0].rsplit('/', 1)[0]}/{me}.result", "w") as f:
    f.write(" ".join(seen))
while not all(os.path.exists(r) for r in results):
    time.sleep(0.005)
os._exit(0)
"""


def test_a_group_stops_in_reverse_start_order(tmp_path: Path):
    names = ["first", "second", "third"]
    pids_file = tmp_path / "pids"
    results = [str(tmp_path / f"{n}.result") for n in names]
    with ProcessGroup(tmp_path) as group:
        for name in names:
            child = group.start(name, [PY, "-c", ORDER_CHILD, str(pids_file), name, *results])
            _wait(lambda child=child: "ready" in child.log(), 20, f"{name} ready")
        pids_file.write_text("".join(f"{c.name} {c.pid}\n" for c in group.children))
        codes = group.stop_all(grace_s=20.0)
    assert list(codes) == ["third", "second", "first"]
    assert codes == {"third": 0, "second": 0, "first": 0}, {n: group.log(n) for n in names}
    seen = {n: (tmp_path / f"{n}.result").read_text().split() for n in names}
    # When the first-started child got its TERM, the two started after it already had theirs.
    assert seen["first"] == ["second", "third"], seen
    assert "third" in seen["second"], seen


def test_leaving_the_group_stops_every_child_even_on_an_error(tmp_path: Path):
    with pytest.raises(RuntimeError), ProcessGroup(tmp_path, grace_s=0.5) as group:
        a = _child(group, "a", "exit", tmp=tmp_path)
        b = _child(group, "b", "ignore", tmp=tmp_path)
        raise RuntimeError("the test failed")
    assert a.returncode == -signal.SIGTERM and b.returncode == -signal.SIGKILL
    assert group["b"] is b and group.log("a").startswith("ready")
    with pytest.raises(KeyError, match="'c'"):
        group["c"]


def test_the_pid_reuse_guard_never_signals_a_reaped_child(tmp_path: Path):
    child = start([PY, "-c", "pass"], name="brief", log=tmp_path / "brief.log")
    assert child.wait(20) == 0  # reaped: its pid may now be anyone's
    assert child.signal(signal.SIGTERM) is False
    assert child.stop(grace_s=0.1) == 0
    assert stop_all([child]) == {"brief": 0}

    # Exited but not reaped yet (a zombie): its pid is still held, the signal is safe.
    zombie = start([PY, "-c", "pass"], name="zombie", log=tmp_path / "zombie.log")
    _wait(lambda: _state(zombie.pid) == "Z", 20, "the child to exit")
    assert zombie.signal(0) is False  # poll() reaps it first: nothing is sent
    assert zombie.returncode == 0


def test_a_missing_program_is_an_error_naming_the_child(tmp_path: Path):
    with pytest.raises(ProcessError, match="ghost: cannot start"):
        start([str(tmp_path / "no-such-program")], name="ghost")


def test_a_niced_parent_passes_its_niceness_to_the_childs_autogroup(tmp_path: Path):
    """A child leads a new session, so (with scheduler autogroups, Debian's default) it gets an
    autogroup of its own whose nice is 0 unless start() passes the parent's on: without that,
    `nice swarm run` would compete with the rest of the machine at full weight."""
    script = tmp_path / "spawn.py"
    script.write_text(
        "import sys\n"
        "from swarm.process import start\n"
        "c = start([sys.executable, '-c', 'import time; time.sleep(5)'], name='s')\n"
        "print(open(f'/proc/{c.pid}/autogroup').read().split()[-1], flush=True)\n"
        "c.stop()\n"
    )
    if not Path("/proc/self/autogroup").exists():
        pytest.skip("this kernel has no scheduler autogroups")
    base = os.nice(0)  # make test may run at another niceness (a rehearsal at -10)
    for niceness in (19, 0):
        effective = min(base + niceness, 19)
        want = str(effective) if effective > 0 else "0"
        out = subprocess.run(["nice", "-n", str(niceness), sys.executable, str(script)],
                             capture_output=True, text=True, timeout=30, cwd=Path(__file__).parent.parent)
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == want, (niceness, out.stdout, out.stderr)
