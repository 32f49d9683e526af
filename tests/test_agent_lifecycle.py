"""agent_proc.lifecycle: which fleet command is valid in which state, and the CLI options."""

from __future__ import annotations

import pytest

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
