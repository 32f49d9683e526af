"""agent_proc.lifecycle: which fleet command is valid in which state, and the CLI options."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from agent_proc import AGENT_ENVIRONMENT
from agent_proc.__main__ import build_parser, options_from_args
from agent_proc.lifecycle import refusal
from swarm.errors import SwarmError


def ok(kind: str, phase: str, **kw) -> bool:
    kw.setdefault("has_config", True)
    return refusal(kind, phase, **kw) == ""  # type: ignore[arg-type]


def test_nothing_before_the_vehicle_is_connected():
    for kind in ("takeoff", "start", "hold", "resume", "stop", "land"):
        assert "not connected" in refusal(kind, "connecting", has_config=False, t0_ns=1)


def test_takeoff_and_start_need_a_configuration():
    assert refusal("takeoff", "waiting_config", has_config=False) == (
        "takeoff: no configuration accepted yet (state waiting_config)"
    )
    assert "no configuration" in refusal("start", "waiting_config", has_config=False, t0_ns=5)
    assert refusal("start", "ready", has_config=True) == "start: the command has no t0_ns"


def test_start_is_accepted_before_ready_and_repeats_are_harmless():
    for phase in ("configured", "arming", "taking_off", "ready", "stopped", "landed", "error"):
        assert ok("start", phase, t0_ns=10), phase
    assert ok("start", "running", t0_ns=10, running_t0_ns=10)
    assert "already running with t0_ns=9" in refusal(
        "start", "running", has_config=True, t0_ns=10, running_t0_ns=9
    )
    assert not ok("start", "landing", t0_ns=10)


def test_hold_resume_stop_land():
    assert ok("hold", "running") and not ok("hold", "ready")
    assert refusal("hold", "ready", has_config=True) == "hold: not running (state ready)"
    assert ok("resume", "running") and not ok("resume", "stopped")
    for phase in ("arming", "taking_off", "ready", "running", "stopped"):
        assert ok("stop", phase)
    assert not ok("stop", "configured") and not ok("stop", "landed")
    for phase in ("arming", "taking_off", "ready", "running", "stopped", "error", "landing", "landed"):
        assert ok("land", phase)
    assert not ok("land", "configured")
    assert not ok("takeoff", "running") and ok("takeoff", "landed") and ok("takeoff", "stopped")


def test_cli_defaults_follow_px4_ports():
    args = build_parser().parse_args(["--fleet", "f", "--id", "3"])
    opts = options_from_args(args)
    assert opts.mavlink == "udpin:0.0.0.0:14542"
    assert opts.mavlink_out == ("127.0.0.1", 14582)
    assert opts.vehicle_sysid == 3 and opts.on_exit == "hold"
    args = build_parser().parse_args(
        ["--fleet", "f", "--id", "2", "--agent-port-base", "20000", "--plant-port-base", "21000",
         "--vehicle-sysid", "0", "--connect", "tcp/10.0.0.1:7447", "--zenoh-mode", "client"]
    )
    opts = options_from_args(args)
    assert opts.mavlink == "udpin:0.0.0.0:20001" and opts.mavlink_out == ("127.0.0.1", 21001)
    assert opts.vehicle_sysid is None
    assert opts.zenoh.mode == "client" and opts.zenoh.connect == ("tcp/10.0.0.1:7447",)
    custom = options_from_args(build_parser().parse_args(["--fleet", "f", "--id", "1", "--mavlink", "udpout:1.2.3.4:5"]))
    assert custom.mavlink == "udpout:1.2.3.4:5" and custom.mavlink_out is None
    with pytest.raises(SwarmError, match="agent ids start at 1"):
        options_from_args(build_parser().parse_args(["--fleet", "f", "--id", "0"]))


def test_stop_is_accepted_in_error_and_phase_is_the_wire_state():
    from typing import get_args

    from swarm.messages import LIFECYCLE_STATES

    assert ok("stop", "error") and ok("land", "error") and ok("takeoff", "error")
    assert not ok("hold", "error") and not ok("resume", "error")
    from agent_proc.lifecycle import Phase

    assert get_args(Phase) == LIFECYCLE_STATES  # one list: the agent's phases are the wire's


# --- the agent's own recovery from a vehicle failure, on a fake vehicle and a manual clock ------


class FakeLink:
    """What Agent uses of VehicleLink: a vehicle at mission altitude whose mode, arming and
    heartbeat the test sets (the real failsafe is in test_faults.py)."""

    def __init__(self, clock) -> None:
        from swarm.mavlink.link import LinkStats
        from swarm.mavlink.px4 import PX4

        self.autopilot = PX4
        self.clock = clock
        self.on_state = None
        self.stats = LinkStats()
        self.armed = True
        self.mode_name = "OFFBOARD"
        self.beat_ns = clock.now_ns()
        self.arms = 0
        self.fail_arm = False
        self.sent = 0

    @property
    def in_offboard(self) -> bool:
        return self.mode_name == "OFFBOARD"

    def heartbeat_age_s(self) -> float:
        return (self.clock.now_ns() - self.beat_ns) / 1e9

    def beat(self) -> None:
        self.beat_ns = self.clock.now_ns()

    def stream_for_control(self, rate_hz: float) -> None:
        self.stream_rate_hz = rate_hz

    def state(self):
        from swarm.mavlink.link import VehicleState

        now = self.clock.now_ns()
        return VehicleState(
            system_id=1, stamp_ns=now, received_ns=now, time_boot_ms=0,
            position_local_ned_m=(0.0, 0.0, -10.0), velocity_ned_m_s=(0.0, 0.0, 0.0),
            lat_deg=52.0, lon_deg=6.0, alt_m=10.0, relative_alt_m=10.0, yaw_rad=0.0,
            geodetic_source="local+origin", updates=1,
        )

    def send_velocity_body(self, _v) -> None:
        self.sent += 1

    def arm(self, **_kw) -> None:
        from swarm.errors import VehicleError

        self.arms += 1
        if self.fail_arm:
            raise VehicleError("vehicle 1: arm not acknowledged")
        self.armed = True

    def set_mode_offboard(self, **_kw) -> None:
        self.mode_name = "OFFBOARD"

    def hold(self, **_kw) -> None:
        self.mode_name = "AUTO.LOITER"

    def land(self, **_kw) -> None:
        self.mode_name = "AUTO.LAND"


def test_agent_back_into_the_mission_after_a_vehicle_failure(fleet: str) -> None:
    """error -> (heartbeat fresh) takeoff -> start(same t0) -> running, at most once per 3 s;
    no AgentState while in error or recovering; stop ends it."""
    import time
    import uuid
    from pathlib import Path

    from harness import plan_configs

    from agent_proc.agent import RECOVER_PERIOD_S, Agent, AgentOptions
    from swarm.clock import ManualClock
    from swarm.messages import FleetCommand, encode
    from swarm.net import transport

    square = Path(__file__).resolve().parents[1] / "scenarios" / "paper_square.toml"
    cfg = plan_configs(square, fleet)[1]
    clock = ManualClock(time.time_ns())
    link = FakeLink(clock)
    with transport.open_session() as session:
        agent = Agent(AgentOptions(fleet=fleet, agent_id=1, mavlink="fake"), session, link, clock=clock)
        published: list[int] = []  # stamps of the AgentStates put on the wire
        put = agent.state_pub.put
        agent.state_pub.put = lambda st: (published.append(st.stamp_ns), put(st))[1]
        phases: list[str] = []
        entered: dict[str, int] = {}  # phase -> when the latest entry into it was seen

        def run(seconds: float, beat: bool = True) -> None:
            for _ in range(round(seconds / 0.02)):
                clock.advance_ns(20_000_000)
                if beat:
                    link.beat()
                agent.tick()
                if not phases or phases[-1] != agent.phase:
                    phases.append(agent.phase)
                    entered[agent.phase] = clock.now_ns()

        def command(kind: str, t0_ns: int | None = None) -> None:
            agent._on_command(FleetCommand(cmd_id=f"{kind}-{uuid.uuid4().hex[:6]}", kind=kind,
                                           issued_ns=clock.now_ns(), t0_ns=t0_ns, targets=[1]))

        try:
            assert agent._on_config(encode(cfg)).ok
            run(0.1)
            command("takeoff")
            run(1.5)
            assert agent.phase == "ready", phases
            t0 = clock.now_ns()
            command("start", t0_ns=t0)
            run(3.0)  # past MODE_GRACE_S since the switch to OFFBOARD
            assert agent.phase == "running" and agent.t0_ns == t0
            assert published and published[-1] > clock.now_ns() - 100_000_000

            # 1. The heartbeat stops (3 s: link lost): error; no recovery while it is stale.
            run(3.5, beat=False)
            assert agent.phase == "error" and "no heartbeat" in agent.last_error, phases
            failed_ns, arms = entered["error"], link.arms
            run(2.0, beat=False)
            assert agent.phase == "error" and link.arms == arms
            assert agent.reported_state() == "error"
            # Back: the vehicle failed safe to HOLD meanwhile; takeoff -> start(t0) on its own.
            link.mode_name = "AUTO.LOITER"
            phases.clear()
            run(0.02)
            assert agent.phase == "arming" and agent.pending_t0_ns == t0 and link.arms == arms + 1
            run(1.5)
            # (ready -> running within one tick: the start's t0 is past)
            assert phases in (["arming", "taking_off", "running"],
                              ["arming", "taking_off", "ready", "running"]), phases
            assert agent.t0_ns == t0 and agent._recover_t0_ns is None
            back_ns = entered["running"]
            assert not [s for s in published if failed_ns <= s < back_ns]
            assert published[-1] > back_ns - 100_000_000  # running in OFFBOARD again: published

            # 2. A failsafe to HOLD with a fresh heartbeat, and the first retry fails: one
            #    attempt per RECOVER_PERIOD_S, status in error keeps the mission t0.
            run(3.0)
            link.mode_name, link.fail_arm = "AUTO.LOITER", True
            arms, mark = link.arms, len(published)
            run(0.04)
            assert agent.phase == "error" and link.arms == arms + 1
            assert "recovery failed" in agent.last_error and "left OFFBOARD" in agent.last_error
            run(RECOVER_PERIOD_S - 0.2)
            assert agent.phase == "error" and link.arms == arms + 1
            assert len(published) == mark  # nothing for the neighbours while in error
            link.fail_arm = False
            run(0.4)
            assert agent.phase in ("arming", "taking_off") and link.arms == arms + 2
            run(1.5)
            assert agent.phase == "running" and agent.t0_ns == t0

            # 3. stop in error is accepted and ends the recovery.
            run(3.0)
            link.mode_name = "AUTO.LOITER"
            link.fail_arm = True
            run(0.04)
            assert agent.phase == "error"
            command("stop")
            assert agent.phase == "stopped" and agent._recover_t0_ns is None
            link.fail_arm = False
            arms = link.arms
            run(RECOVER_PERIOD_S + 1.0)
            assert agent.phase == "stopped" and link.arms == arms
        finally:
            agent.stop.set()
            agent.shutdown()


class SteppingLink(FakeLink):
    """A FakeLink on the lockstep plant's terms: the setpoint of an instant is the last one the
    plant waited for, so it steps at once and the telemetry of the next instant is in before
    the agent's tick has ended (what a fast plant does to a slow tick)."""

    period_ns = 20_000_000

    def send_velocity_body(self, v) -> None:
        super().send_velocity_body(v)
        self.clock.advance_ns(self.period_ns)


def test_a_scheduled_stop_falls_due_by_the_tick_instant_not_by_the_clock_after_the_send(fleet: str) -> None:
    """The control tick at the stop's instant is computed (and reported), then the stop applies:
    the agent must not take the clock that the plant advanced during the tick for the tick's
    instant (CI, 2026-12-20: one run lacked agent 1's report at t0 + 20 s, the stop instant)."""
    import time
    from pathlib import Path

    from harness import plan_configs

    from agent_proc.agent import Agent, AgentOptions
    from swarm.clock import ManualClock
    from swarm.messages import FleetCommand, encode
    from swarm.net import transport

    square = Path(__file__).resolve().parents[1] / "scenarios" / "paper_square.toml"
    cfg = plan_configs(square, fleet)[1]
    clock = ManualClock(time.time_ns() // 20_000_000 * 20_000_000)
    link = SteppingLink(clock)
    with transport.open_session() as session:
        agent = Agent(AgentOptions(fleet=fleet, agent_id=1, mavlink="fake"), session, link, clock=clock)
        reports: list[int] = []
        put = agent.control_pub.put
        agent.control_pub.put = lambda r: (reports.append(r.stamp_ns), put(r))[1]
        try:
            assert agent._on_config(encode(cfg)).ok
            agent.tick()
            agent._on_command(FleetCommand(cmd_id="takeoff-1", kind="takeoff", issued_ns=clock.now_ns(), targets=[1]))
            for _ in range(200):
                link.beat()
                agent.tick()  # the link's send stepped the clock: no advance here
                if agent.phase == "ready":
                    break
            assert agent.phase == "ready"
            t0 = clock.now_ns()
            agent._on_command(FleetCommand(cmd_id="start-1", kind="start", issued_ns=t0, t0_ns=t0, targets=[1]))
            stop_ns = t0 + 50 * SteppingLink.period_ns
            agent._schedule(FleetCommand(cmd_id="stop-1", kind="stop", issued_ns=t0, at_ns=stop_ns, targets=[1]))
            while clock.now_ns() <= stop_ns:
                link.beat()
                before = clock.now_ns()
                agent.tick()
                if before < stop_ns:
                    assert agent.phase == "running", (before - t0, agent.phase)
            assert agent.phase == "stopped"
            assert reports[-1] == stop_ns  # the stop instant's tick was computed, then the stop
            assert reports == list(range(t0 + SteppingLink.period_ns, stop_ns + 1, SteppingLink.period_ns))
        finally:
            agent.stop.set()
            agent.shutdown()


_ENTRY_ENV = """
import os, runpy, sys
which = sys.argv[1]
if which == "import":  # what a launcher or a test does for the parser
    import agent_proc.__main__
elif which == "python -m":
    sys.argv = ["agent_proc", "--help"]
    try:
        runpy.run_module("agent_proc", run_name="__main__")
    except SystemExit:
        pass
elif which == "swarm-agent":
    import agent_proc
    try:
        agent_proc.main(["--help"])
    except SystemExit:
        pass
import agent_proc
print(sorted(k for k, v in agent_proc.AGENT_ENVIRONMENT.items() if os.environ.get(k) == v))
"""


@pytest.mark.parametrize("which", ["import", "python -m", "swarm-agent"])
def test_only_the_agents_entry_points_take_the_agents_environment(which):
    """Importing agent_proc.__main__ (for its parser, as tests and launchers do) leaves the
    importer's environment alone: it once set the agent's one-worker Zenoh runtime in pytest's
    own environment, so every router the suite started next ran on it, and a router on one
    worker routes nothing while it pushes into a blackholed client (tests/test_router_stall.py).
    `python -m agent_proc` and `swarm-agent` (agent_proc.main) still set it for themselves."""
    env = {k: v for k, v in os.environ.items() if k not in AGENT_ENVIRONMENT}
    proc = subprocess.run([sys.executable, "-c", _ENTRY_ENV, which], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    expected = [] if which == "import" else sorted(AGENT_ENVIRONMENT)
    assert proc.stdout.split("\n")[-2] == repr(expected), proc.stdout
