"""swarm.geo: the flat-earth conversion shared by the plant and the agents."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.geo import (
    Geodetic,
    geodetic_difference_ned,
    geodetic_to_ned,
    ned_scales,
    ned_to_geodetic,
)

ZURICH = Geodetic(47.397742, 8.545594, 488.0)

km = st.floats(min_value=-1000.0, max_value=1000.0, allow_nan=False)
lat = st.floats(min_value=-80.0, max_value=80.0, allow_nan=False)
lon = st.floats(min_value=-179.9, max_value=179.9, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(lat, lon, st.floats(min_value=-100.0, max_value=3000.0), km, km, km)
def test_round_trip_is_exact_within_a_kilometre(lat0, lon0, alt0, n, e, d):
    origin = Geodetic(lat0, lon0, alt0)
    g = ned_to_geodetic(origin, [n, e, d])
    back = geodetic_to_ned(origin, g.lat_deg, g.lon_deg, g.alt_m)
    assert np.max(np.abs(back - [n, e, d])) < 1e-6


def test_round_trip_vectorized_and_scalar_agree():
    rng = np.random.default_rng(1)
    ned = rng.uniform(-1000, 1000, (500, 3))
    g = ned_to_geodetic(ZURICH, ned)
    assert g.lat_deg.shape == (500,)
    back = geodetic_to_ned(ZURICH, g.lat_deg, g.lon_deg, g.alt_m)
    assert np.max(np.abs(back - ned)) < 1e-6
    one = ned_to_geodetic(ZURICH, ned[7])
    assert isinstance(one.lat_deg, float)
    assert one.lat_deg == g.lat_deg[7] and one.lon_deg == g.lon_deg[7]


def test_scales_match_known_values_and_directions():
    k_n, k_e = ned_scales(0.0)
    assert abs(k_n - 110574.3) < 1.0  # metres per degree of latitude at the equator (WGS84)
    assert abs(k_e - 111319.5) < 1.0
    g = ned_to_geodetic(ZURICH, [100.0, 0.0, 0.0])
    assert g.lat_deg > ZURICH.lat_deg and g.lon_deg == ZURICH.lon_deg
    g = ned_to_geodetic(ZURICH, [0.0, 100.0, -10.0])
    assert g.lon_deg > ZURICH.lon_deg and abs(g.alt_m - 498.0) < 1e-9


@settings(max_examples=200, deadline=None)
@given(km, km, km, km, km, km)
def test_difference_is_exactly_antisymmetric_and_close_to_truth(n1, e1, d1, n2, e2, d2):
    a = ned_to_geodetic(ZURICH, [n1, e1, d1])
    b = ned_to_geodetic(ZURICH, [n2, e2, d2])
    ab = geodetic_difference_ned(a, b)
    ba = geodetic_difference_ned(b, a)
    assert np.array_equal(ab, -ba)
    truth = np.array([n1 - n2, e1 - e2, d1 - d2])
    # The midpoint plane differs from the origin's by ~1.6e-4 relative per km of latitude.
    assert np.max(np.abs(ab - truth)) <= 1e-6 + 4e-4 * np.linalg.norm(truth)
    exact = geodetic_difference_ned(a, b, reference=ZURICH)
    assert np.max(np.abs(exact - truth)) < 1e-6


def test_antimeridian_wraps():
    origin = Geodetic(10.0, 179.9995, 0.0)
    g = ned_to_geodetic(origin, [0.0, 200.0, 0.0])
    assert -180.0 <= g.lon_deg < -179.99
    back = geodetic_to_ned(origin, g.lat_deg, g.lon_deg, g.alt_m)
    assert np.max(np.abs(back - [0.0, 200.0, 0.0])) < 1e-6
