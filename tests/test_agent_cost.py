"""What an agent process costs (issue 14): the plain-float paths of the per-tick and per-message
work give the numbers of the numpy paths they replace."""

from __future__ import annotations

import numpy as np
import pytest

from swarm import geo
from swarm.formation import law, scaling
from swarm.messages import ScalingConstantRate, ScalingNone, ScalingRamp, ScalingSine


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

