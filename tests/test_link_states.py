"""The vehicle link's states, fed real MAVLink frames (packed and parsed by pymavlink), no socket.

A lockstep plant repeats its telemetry while sim time stands (sitl_plant.lockstep), so the same
LOCAL_POSITION_NED instant can come twice, with the instant's ATTITUDE and GLOBAL_POSITION_INT
between the copies. The link publishes one state per instant: a second one would carry the
attitude and origin samples that came after the first copy, and a neighbour would hold one or
the other depending on wall time (seen 2026-12-22: two lockstep runs of the same seed differed
from t = 0.38 s, by 1e-5 m in a neighbour's position).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from swarm.clock import SIM_EPOCH_NS
from swarm.mavlink.link import VehicleLink

HOME = (473977418, 85455939, 488000)  # 1e-7 deg, 1e-7 deg, mm


def _frames(*msgs):
    """Each message packed by a vehicle (system 1, component 1) and parsed back."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None)
    out = []
    for m in msgs:
        parsed = rx.parse_buffer(m.pack(tx))
        out.extend(parsed or [])
    return out


def _link_with_home():
    link = VehicleLink("udpin:127.0.0.1:0", system_id=1, autopilot="px4", sim_epoch_ns=SIM_EPOCH_NS)
    states = []
    link.on_state = states.append
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )
    home = mavlink.MAVLink_home_position_message(*HOME, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    for f in _frames(hb, home):
        link._handle(f, 0)
    return link, states


def _instant(ms: int, x: float, yaw: float):
    local = mavlink.MAVLink_local_position_ned_message(ms, x, 2.0, -10.0, 1.0, 0.0, 0.0)
    glob = mavlink.MAVLink_global_position_int_message(ms, HOME[0] + int(x * 90), HOME[1] + 27, HOME[2] + 10000,
                                                       10000, 100, 0, 0, 0)
    att = mavlink.MAVLink_attitude_message(ms, 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
    return local, glob, att


def test_a_repeated_instant_is_published_once_and_unchanged():
    link, states = _link_with_home()
    for f in _frames(*_instant(20, 0.0, 0.1), *_instant(40, 0.5, 0.2)):
        link._handle(f, 0)
    first = [s for s in states if s.time_boot_ms == 40]
    assert len(first) == 1 and abs(first[0].yaw_rad - 0.1) < 1e-6  # ATTITUDE(40) comes after LOCAL(40)
    # The plant repeats instant 40 (sim time stands): nothing new is published.
    for f in _frames(*_instant(40, 0.5, 0.2), *_instant(40, 0.5, 0.2)):
        link._handle(f, 0)
    assert [s.time_boot_ms for s in states if s.time_boot_ms == 40] == [40]
    assert link.state() == first[0]
    # The next instant is published as always.
    for f in _frames(*_instant(60, 1.0, 0.3)):
        link._handle(f, 0)
    assert [s.time_boot_ms for s in states][-1] == 60


def test_an_instant_that_could_not_be_published_yet_is_published_by_its_repeat():
    """Before the origin is known a LOCAL_POSITION_NED publishes nothing; its repeat (sim time
    standing at the epoch) must, or the agent would wait for a first state for ever."""
    link = VehicleLink("udpin:127.0.0.1:0", system_id=1, autopilot="px4", sim_epoch_ns=SIM_EPOCH_NS)
    states = []
    link.on_state = states.append
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE, 3
    )
    local, _glob, att = _instant(0, 0.0, 0.1)
    for f in _frames(hb, local, att):
        link._handle(f, 0)
    assert states == []  # no geodetic reference yet
    home = mavlink.MAVLink_home_position_message(*HOME, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    for f in _frames(home, local):
        link._handle(f, 0)
    assert [s.time_boot_ms for s in states] == [0]
