"""What an agent process costs (issue 14): the plain-float and codec fast paths of the per-tick
and per-message work give the numbers and bytes of the numpy and pymavlink paths they replace."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from swarm import geo  # noqa: E402
from swarm.formation import law, scaling  # noqa: E402
from swarm.mavlink import udp  # noqa: E402
from swarm.mavlink.commands import send_velocity_target  # noqa: E402
from swarm.messages import ScalingConstantRate, ScalingNone, ScalingRamp, ScalingSine  # noqa: E402


def _points(rng: np.random.Generator, n: int) -> list[geo.Geodetic]:
    return [
        geo.Geodetic(float(rng.uniform(-80, 80)), float(rng.uniform(-180, 180)), float(rng.uniform(-100, 3000)))
        for _ in range(n)
    ]


def test_difference_ned_m_is_geodetic_difference_ned_bit_for_bit():
    rng = np.random.default_rng(14)
    points = _points(rng, 400)
    near = [geo.Geodetic(p.lat_deg + 1e-4, p.lon_deg - 2e-4, p.alt_m + 3.0) for p in points]
    for a, b in zip(points, points[1:] + near, strict=False):
        assert list(geo.difference_ned_m(a, b)) == geo.geodetic_difference_ned(a, b).tolist()
    for a, b in zip(points, near, strict=True):  # neighbours (no wrap): exactly antisymmetric
        assert geo.difference_ned_m(a, b) == tuple(-x for x in geo.difference_ned_m(b, a))
    a, b = geo.Geodetic(10.0, 179.9999, 5.0), geo.Geodetic(10.0001, -179.9999, 7.0)  # the wrap
    assert list(geo.difference_ned_m(a, b)) == geo.geodetic_difference_ned(a, b).tolist()


def test_ned_to_geodetic_of_one_point_is_the_array_result():
    rng = np.random.default_rng(15)
    for origin in _points(rng, 300):
        ned = tuple(float(x) for x in rng.uniform(-5e3, 5e3, 3))
        fast = geo.ned_to_geodetic(origin, ned)
        assert tuple(fast) == tuple(geo.ned_to_geodetic(origin, np.array(ned)))
        assert all(type(v) is float for v in fast)


@pytest.mark.parametrize(
    "spec",
    [
        ScalingNone(),
        ScalingConstantRate(rate=0.01),
        ScalingSine(amplitude=0.26667, omega=1.5),
        ScalingRamp(scale_from=1.0, scale_to=1.6, start_s=2.0, duration_s=5.0),
    ],
    ids=lambda s: type(s).__name__,
)
def test_scaling_of_one_instant_is_the_array_result(spec):
    t = np.concatenate([np.linspace(-3.0, 40.0, 997), [0.0, 2.0, 7.0]])
    s_array, ds_array = scaling.s_of_t(spec, t), scaling.ds_of_t(spec, t)
    for i, ti in enumerate(t.tolist()):
        assert float(scaling.s_of_t(spec, ti)) == float(s_array[i])
        assert float(scaling.ds_of_t(spec, ti)) == float(ds_array[i])


def test_agent_velocity_floats_is_the_vectorized_law_to_rounding():
    rng = np.random.default_rng(16)
    for _ in range(500):
        deg, dims = int(rng.integers(1, 7)), int(rng.integers(2, 4))
        z = rng.normal(size=(deg, dims)) * 10.0
        role = rng.choice([law.TAIL, law.HEAD], deg)
        d, mu = rng.uniform(5.0, 20.0, deg), rng.normal(size=deg)
        norm = np.linalg.norm(z, axis=1)
        coeff = -5.0 * role * (norm - d) + mu
        want = coeff @ (z / norm[:, None])
        got = law.agent_velocity_floats(z.tolist(), role.tolist(), d.tolist(), mu.tolist(), 5.0)
        assert np.max(np.abs(np.array(got) - want)) <= 1e-15 * np.sum(np.abs(coeff))
        assert law.agent_velocity(z, role, d, mu, 5.0).tolist() == list(got)


class _Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.frames.append(bytes(buf))


def _mav(seq: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(_Sink(), srcSystem=245, srcComponent=191)
    mav.seq = seq
    return mav


def test_unsigned_setpoint_is_the_frame_pymavlink_packs():
    for seq, velocity, boot_ms in [(0, (1.5, -0.25, 0.125), 0), (255, (0.0, 0.0, 0.0), 123456), (17, (-3.0, 2.0, -1e-3), 7)]:
        fast, slow = _mav(seq), _mav(seq)
        send_velocity_target(fast, 3, 1, velocity, frame=8, type_mask=1479, time_boot_ms=boot_ms)
        slow.set_position_target_local_ned_send(boot_ms, 3, 1, 8, 1479, 0.0, 0.0, 0.0, *velocity, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert fast.file.frames == slow.file.frames
        assert (fast.seq, fast.total_packets_sent, fast.total_bytes_sent) == (
            slow.seq, slow.total_packets_sent, slow.total_bytes_sent
        )


def test_signed_setpoint_goes_through_pymavlink():
    mav = _mav(0)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    send_velocity_target(mav, 3, 1, (1.0, 0.0, 0.0))
    frame = mav.file.frames[0]
    assert frame[2] & mavlink.MAVLINK_IFLAG_SIGNED and len(frame) == 12 + frame[1] + 13


def test_telemetry_datagram_decodes_as_pymavlink_decodes_it():
    enc = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    msgs = [
        enc.local_position_ned_encode(1234, 1.5, -2.25, -10.0, 0.5, 0.0, -0.125),
        enc.global_position_int_encode(1234, 473977418, 85455939, 498000, 10000, 12, -3, 0, 9000),
        enc.attitude_encode(1234, 0.0, 0.0, -2.5, 0.0, 0.0, 0.25),
    ]
    data = b"".join(m.pack(enc) for m in msgs)
    fast = udp.parse_telemetry(data)
    assert fast is not None and [m.get_type() for m in fast] == [m.get_type() for m in msgs]
    assert all(m.get_srcSystem() == 2 and m.get_srcComponent() == 1 for m in fast)
    parsed = mavlink.MAVLink(None).parse_buffer(data)
    for got, want in zip(fast, parsed, strict=True):
        for name in want.get_fieldnames():
            assert getattr(got, name) == getattr(want, name), name
    # anything else is left to pymavlink: another message, a bad CRC, garbage
    heartbeat = enc.heartbeat_encode(2, 12, 1, 0, 4).pack(enc)
    assert udp.parse_telemetry(data + heartbeat) is None
    assert udp.parse_telemetry(data[:-1] + bytes([data[-1] ^ 0xFF])) is None
    assert udp.parse_telemetry(b"\x00" + data) is None


def test_the_agent_process_loads_neither_mavutil_nor_a_mavlink_1_dialect():
    import subprocess
    import sys

    code = (
        "from agent_proc import set_agent_environment; set_agent_environment()\n"
        "import sys, agent_proc.__main__, agent_proc.process\n"
        "print(sorted(m for m in sys.modules if m == 'pymavlink.mavutil' or m.startswith('pymavlink.dialects.')))\n"
    )
    # as the launcher starts it: not with the MAVLINK_DIALECT=all that importing mavutil put here
    env = {k: v for k, v in os.environ.items() if k not in ("MAVLINK_DIALECT", "MAVLINK20")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout
    assert out.strip() == "['pymavlink.dialects.v20', 'pymavlink.dialects.v20.common']"


def test_a_mavlink_1_object_still_sends_mavlink_1():
    from pymavlink.dialects.v10 import common as mavlink1

    mav = mavlink1.MAVLink(_Sink(), srcSystem=245, srcComponent=191)
    send_velocity_target(mav, 3, 1, (1.0, 0.0, 0.0))
    assert mav.file.frames[0][0] == 0xFE


def test_to_ned_m_of_one_point_is_geodetic_to_ned_bit_for_bit():
    rng = np.random.default_rng(17)
    for origin in _points(rng, 300):
        lat, lon, alt = origin.lat_deg + rng.uniform(-1e-3, 1e-3), origin.lon_deg + rng.uniform(-1e-3, 1e-3), origin.alt_m + 5.0
        assert list(geo.to_ned_m(origin, lat, lon, alt)) == geo.geodetic_to_ned(origin, lat, lon, alt).tolist()
    origin = geo.Geodetic(10.0, 179.9999, 5.0)  # the wrap
    assert list(geo.to_ned_m(origin, 10.0001, -179.9999, 7.0)) == geo.geodetic_to_ned(origin, 10.0001, -179.9999, 7.0).tolist()


_WITHOUT_NUMPY = """
import sys
from agent_proc import set_agent_environment; set_agent_environment()
import agent_proc.__main__, agent_proc.process
import msgspec
from swarm import geo
from swarm.formation import control
from swarm.mavlink.timesync import OriginEstimate
from swarm.messages import AgentConfig, AgentState
configs, states, now_ns, t0_ns = msgspec.json.decode(sys.stdin.buffer.read())
states = {s["agent_id"]: msgspec.convert(s, AgentState) for s in states}
origin = OriginEstimate()
origin.report(geo.Geodetic(47.397742, 8.545594, 488.0), "home_position")
origin.add(473977420, 85455940, 488000, (0.5, 0.25, -0.1))
origin.report(geo.Geodetic(47.397743, 8.545594, 488.0), "home_position")
out = []
for raw in configs:
    cfg = msgspec.convert(raw, AgentConfig)
    assert control.check_config(cfg, fleet=cfg.fleet, agent_id=cfg.agent_id) == ""
    own = states[cfg.agent_id]
    out.append([list(control.compute_command(cfg, own, states, now_ns, t0_ns).command_body_m_s),
                list(control.takeoff_command(cfg, own, now_ns))])
from swarm.mavlink import codec
signature = codec.Signing(bytes(range(32))).sign(b"frame", 1_700_000_000_000_000_000)
print(msgspec.json.encode({
    "numpy": sorted(m for m in sys.modules if m.split(".")[0] == "numpy"), "out": out,
    "openssl": sys.modules.get("_hashlib") is not None, "signature": signature.hex(),
}).decode())
"""


def test_an_agent_flies_its_ticks_without_numpy():
    """An agent process (issue 14: numpy is ~19 MB of its memory) checks its configuration and
    computes its ticks without importing numpy, and gets the numbers it would get with it; it
    signs without OpenSSL."""
    import subprocess
    import sys

    import msgspec

    from swarm.formation import control
    from swarm.messages import AgentConfig, AgentState, ConfigEdge, MuComponents, ScalingSine

    origin = geo.Geodetic(47.397742, 8.545594, 488.0)
    ned = {1: (0.0, 0.0), 2: (15.2, 0.3), 3: (14.8, 15.1), 4: (-0.2, 14.9)}
    t0_ns, now_ns = 1_700_000_000_000_000_000, 1_700_000_003_000_000_000
    states = {}
    for i, (n, e) in ned.items():
        g = geo.ned_to_geodetic(origin, (n, e, -10.0))
        states[i] = AgentState(
            agent_id=i, seq=1, stamp_ns=now_ns - 15_000_000, lat_deg=g.lat_deg, lon_deg=g.lon_deg, alt_m=g.alt_m,
            velocity_ned_m_s=[1.0, -0.5, 0.1], yaw_rad=0.3 * i, position_local_ned_m=[n, e, -9.0],
        )
    edges = [(1, 2), (2, 3), (3, 1), (4, 3), (4, 1)]
    configs = [
        AgentConfig(
            fleet="unit", agent_id=i, config_id=7, dims=2, gain=5.0, altitude_m=10.0,
            scaling=ScalingSine(amplitude=0.2, omega=1.5),
            edges=[
                ConfigEdge(edge=k + 1, tail=t, head=h, d_star_m=15.0 + k, mu=MuComponents(rotation=0.1 * k, scaling=-0.2))
                for k, (t, h) in enumerate(edges) if i in (t, h)
            ],
        )
        for i in ned
    ]
    payload = msgspec.json.encode([configs, list(states.values()), now_ns, t0_ns])
    run = subprocess.run([sys.executable, "-c", _WITHOUT_NUMPY], input=payload, capture_output=True, check=True)
    got = msgspec.json.decode(run.stdout)
    assert got["numpy"] == []
    # nor OpenSSL (libcrypto, 3.4 MB): MAVLink signing's sha256 is CPython's own, the same bytes
    from swarm.mavlink import codec

    assert got["openssl"] is False
    assert got["signature"] == codec.Signing(bytes(range(32))).sign(b"frame", 1_700_000_000_000_000_000).hex()
    assert not any(control.compute_command(c, states[c.agent_id], states, now_ns, t0_ns).holding for c in configs)
    assert got["out"] == [
        [list(control.compute_command(c, states[c.agent_id], states, now_ns, t0_ns).command_body_m_s),
         list(control.takeoff_command(c, states[c.agent_id], now_ns))]
        for c in configs
    ]
