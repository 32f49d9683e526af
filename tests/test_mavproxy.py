"""Acceptance of the plant's ArduPilot personality by a client no one here wrote: MAVProxy,
ArduPilot's own ground station, driven through its command line (mode GUIDED, arm throttle,
takeoff, velocity), with the motion checked in the plant's truth on Zenoh."""

from __future__ import annotations

import math
import subprocess
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from support import PY, free_port_base, new_fleet, wait_for

from swarm.messages import TruthFrame
from swarm.net import keys, transport

pytestmark = pytest.mark.slow

MAVPROXY = Path(PY).parent / "mavproxy.py"  # the `mavproxy` package's script (test extras)


class MavProxy:
    """MAVProxy on the plant's ground-station port; commands typed on its stdin, output read."""

    def __init__(self, gcs_port: int, cwd: Path) -> None:
        assert MAVPROXY.exists(), f"{MAVPROXY} missing: pip install -e '.[test]' (the mavproxy package)"
        self.proc = subprocess.Popen(
            [PY, str(MAVPROXY), f"--master=udpin:127.0.0.1:{gcs_port}", "--no-state",
             "--default-modules=mode,arm,cmdlong,param,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd,
        )
        self.output = ""
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._lock:
                self.output += line

    def wait(self, text: str, timeout_s: float, since: int = 0) -> None:
        wait_for(lambda: text in self.output[since:], timeout_s, f"MAVProxy printing {text!r}:\n{self.output}")

    def say(self, command: str, expect: str, timeout_s: float = 10.0) -> None:
        since = len(self.output)
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        self.wait(expect, timeout_s, since)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def test_mavproxy_sets_guided_arms_takes_off_and_moves_the_vehicle(tmp_path):
    from support import Procs

    fleet = new_fleet("mavproxy")
    agent_base, plant_base, gcs = free_port_base(1), free_port_base(1), free_port_base(1)
    group = Procs(tmp_path)
    frames: list[bytes] = []
    mp = None
    try:
        plant = group.start(
            "plant",
            [PY, "-m", "sitl_plant", "--vehicles", "1", "--fleet", fleet, "--autopilot", "ardupilot",
             "--agent-port-base", str(agent_base), "--plant-port-base", str(plant_base),
             "--gcs-port", str(gcs), "--status-interval-s", "0"],
        )
        wait_for(lambda: "PLANT_READY" in group.log("plant") or plant.poll() is not None, 30, "the plant")
        assert plant.poll() is None, group.log("plant")
        with transport.open_session(transport.ZenohOptions()) as session:
            session.declare_subscriber(keys.plant_truth(fleet), lambda s: frames.append(s.payload.to_bytes()))
            decode = msgspec.json.Decoder(TruthFrame).decode

            def vehicle():
                return decode(frames[-1]).vehicles[0]

            wait_for(lambda: frames, 10, "truth")
            mp = MavProxy(gcs, tmp_path)
            mp.wait("online system 1", 20)
            mp.wait("STABILIZE>", 10)  # ArduCopter boots in STABILIZE
            mp.say("mode GUIDED", "GUIDED>")
            mp.say("arm throttle", "COMPONENT_ARM_DISARM: ACCEPTED")
            mp.say("takeoff 3", "NAV_TAKEOFF: ACCEPTED")
            wait_for(lambda: abs(vehicle().position[2] + 3.0) < 1e-6, 10, "at 3 m in the truth")
            start = np.array(vehicle().position)
            yaw = vehicle().yaw
            for _ in range(3):  # MAVProxy sends one setpoint per command: BODY_NED, velocity only
                mp.say("velocity 1 0 0", "x:1.000000")
                time.sleep(0.5)
            wait_for(lambda: np.linalg.norm(vehicle().velocity) > 0.99, 2, "flying the velocity")
            # GUID_TIMEOUT (3 s) after the last setpoint the vehicle stops, still in GUIDED.
            wait_for(lambda: np.allclose(vehicle().velocity, 0.0), 6, "stopped after GUID_TIMEOUT")
            moved = np.array(vehicle().position) - start
            heading = np.array([math.cos(yaw), math.sin(yaw)])
            across = float(heading[0] * moved[1] - heading[1] * moved[0])
            assert abs(across) < 0.05, f"not along the heading: {moved}"
            assert 3.5 < float(moved[:2] @ heading) < 5.5, f"moved {moved} (1 m/s for ~4 s)"
            assert abs(moved[2]) < 1e-9 and "GUIDED>" in mp.output[-200:]
            mp.say("mode LAND", "LAND>")
            wait_for(lambda: vehicle().position[2] > -1e-6, 15, "landed in the truth")
            mp.wait("DISARMED", 10)
    finally:
        if mp is not None:
            mp.close()
        group.close()
