"""Progress of `swarm run`: one line redrawn in place on a TTY, plain periodic lines when piped."""

from __future__ import annotations

import io
import os
import pty
import re
import select
import subprocess
import sys
import time

import msgspec
import pytest
from support import REPO, free_port_base, new_fleet

from swarm.commands.progress import PIPED_S, Progress, progress_line


def test_progress_line_says_time_states_error_and_rate():
    line = progress_line(12.34, 20.0, {1: "running", 2: "running", 3: "holding"}, 0.0213, 49.8)
    assert line == "t 12.3/20 s | 1 holding, 2 running | max |e| 0.021 m | loop 49.8 Hz"
    assert progress_line(None, 20.0, {}, None, None) == (
        "t -/20 s | no agent heard yet | max |e| - m | loop - Hz"
    )


class _Sample:
    def __init__(self, obj) -> None:
        self.payload = self
        self._data = msgspec.json.encode(obj)

    def to_bytes(self) -> bytes:
        return self._data


class _Session:
    """Records the two subscriptions Progress declares (its callbacks are called by hand)."""

    def __init__(self) -> None:
        self.callbacks = {}

    def declare_subscriber(self, key, callback):
        self.callbacks[key.rsplit("/", 1)[-1]] = callback

        class _Sub:
            def undeclare(self) -> None:
                pass

        return _Sub()


def _fed_progress(stream, tty: bool, now: list[float]) -> tuple[Progress, _Session]:
    session = _Session()
    progress = Progress(session, "f", 20.0, stream, tty=tty, clock=lambda: now[0])
    session.callbacks["status"](_Sample({"agent_id": 1, "state": "running", "loop_rate_hz": 50.0}))
    session.callbacks["status"](_Sample({"agent_id": 2, "state": "running", "loop_rate_hz": 49.5}))
    session.callbacks["status"](_Sample({"oops": 1}))  # not a status: ignored
    edges = [{"error_m": 0.01}, {"error_m": -0.03}]
    session.callbacks["control"](_Sample({"agent_id": 1, "t_s": 3.0, "edges": edges}))
    return progress, session


def test_piped_progress_prints_plain_lines_every_period():
    out, now = io.StringIO(), [0.0]
    progress, _ = _fed_progress(out, tty=False, now=now)
    for k in range(21):
        now[0] = k * 0.5
        progress.tick()
    progress.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 10 // PIPED_S + 1 and "\r" not in out.getvalue()
    assert lines[0] == "progress: t 3.0/20 s | 2 running | max |e| 0.030 m | loop 49.5 Hz"


def test_tty_progress_redraws_one_line():
    out, now = io.StringIO(), [0.0]
    progress, session = _fed_progress(out, tty=True, now=now)
    progress.tick()
    session.callbacks["control"](_Sample({"agent_id": 2, "t_s": 4.0, "edges": [{"error_m": 0.5}]}))
    now[0] = 1.0
    progress.tick()
    progress.close()
    text = out.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1
    assert text.split("\r")[-1].startswith("t 4.0/20 s") and "max |e| 0.500 m" in text


@pytest.mark.slow
def test_swarm_run_under_a_pty_redraws_one_line(tmp_path):
    ports = free_port_base(8)
    cmd = [
        sys.executable,
        "-m",
        "swarm",
        "run",
        str(REPO / "scenarios" / "paper_square.toml"),
        "--out",
        str(tmp_path / "run"),
        "--duration",
        "6",
        "--fleet",
        new_fleet("pty"),
        "--agent-port-base",
        str(ports),
        "--plant-port-base",
        str(ports + 4),
    ]
    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, cwd=REPO, stdin=slave, stdout=slave, stderr=slave)
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        ready, _, _ = select.select([master], [], [], 0.5)
        if ready:
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed the pty
                break
            if not data:
                break
            chunks.append(data)
        elif proc.poll() is not None:
            break
    proc.wait(30)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    assert proc.returncode == 0, text
    redraws = re.findall(r"\rt [\d.-]+/6 s \| [^\r\n]*", text)
    assert len(redraws) >= 6, text
    assert "progress: " not in text  # no plain lines on a TTY
    assert any("running" in r and "max |e|" in r for r in redraws), redraws[-3:]
