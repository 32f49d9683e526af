"""Flat-earth (local tangent plane) conversion between NED metres and geodetic coordinates.

One small module shared by the SITL plant (world NED -> GLOBAL_POSITION_INT) and the agents
(neighbour lat/lon/alt -> relative vectors), so both sides use exactly the same arithmetic.

The map is linear around a reference point: north and east scale by the WGS84 meridian and
prime-vertical radii of curvature at the reference latitude (plus the reference altitude),
down is minus the altitude change. Being linear, geodetic_to_ned is the exact inverse of
ned_to_geodetic (round trip ~1e-9 m over kilometres, only float rounding); the approximation
error against the true ellipsoid is ~1e-4 relative per km of distance from the reference, which
is irrelevant at formation scale.

`geodetic_difference_ned(a, b)` defaults to the midpoint of a and b as the reference: the result
is then exactly antisymmetric (diff(a, b) == -diff(b, a), bit for bit), so two agents of an edge
measure opposite vectors, as distance-based formation control assumes. Passing the plant's world
origin as `reference` reproduces differences of world NED positions (to float rounding).

Angles in degrees (lat_deg, lon_deg), altitudes in metres above mean sea level (alt_m).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import ArrayLike

# numpy is imported by the functions of arrays, not here: an agent process only ever calls the
# one-point functions in plain floats, and numpy is ~19 MB of its memory (issue 14).

__all__ = [
    "Geodetic",
    "WGS84_A_M",
    "WGS84_F",
    "ned_scales",
    "ned_to_geodetic",
    "geodetic_to_ned",
    "geodetic_difference_ned",
    "difference_ned_m",
    "to_ned_m",
]

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
_E2 = WGS84_F * (2.0 - WGS84_F)


class Geodetic(NamedTuple):
    """A geodetic point (or arrays of points): degrees, degrees, metres AMSL."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def ned_scales(lat_deg: float | np.ndarray, alt_m: float | np.ndarray = 0.0) -> tuple:
    """Metres per degree of latitude and of longitude at a reference latitude and altitude."""
    import numpy as np

    lat_rad = np.radians(lat_deg)
    s = np.sin(lat_rad)
    w = np.sqrt(1.0 - _E2 * s * s)
    meridian_m = WGS84_A_M * (1.0 - _E2) / (w * w * w)
    prime_vertical_m = WGS84_A_M / w
    north_m_per_deg = (meridian_m + alt_m) * (math.pi / 180.0)
    east_m_per_deg = (prime_vertical_m + alt_m) * np.cos(lat_rad) * (math.pi / 180.0)
    return north_m_per_deg, east_m_per_deg


def _scales_float(lat_deg: float, alt_m: float) -> tuple[float, float]:
    # ned_scales for one point in plain floats (an agent's per-message and per-tick path): the
    # same operations in the same order, so the same numbers (tests/test_plant_geo.py).
    lat_rad = math.radians(lat_deg)
    s = math.sin(lat_rad)
    w = math.sqrt(1.0 - _E2 * s * s)
    meridian_m = WGS84_A_M * (1.0 - _E2) / (w * w * w)
    prime_vertical_m = WGS84_A_M / w
    return (
        (meridian_m + alt_m) * (math.pi / 180.0),
        (prime_vertical_m + alt_m) * math.cos(lat_rad) * (math.pi / 180.0),
    )


def _wrap_lon_float(lon_deg: float) -> float:
    if lon_deg < -180.0 or lon_deg >= 180.0:
        return (lon_deg + 180.0) % 360.0 - 180.0
    return lon_deg


def _wrap_lon_deg(lon_deg: np.ndarray) -> np.ndarray:
    # Only wraps values outside [-180, 180): leaves ordinary longitudes bit-identical.
    import numpy as np

    lon = np.asarray(lon_deg, dtype=float)
    out_of_range = (lon < -180.0) | (lon >= 180.0)
    if np.any(out_of_range):
        lon = np.where(out_of_range, (lon + 180.0) % 360.0 - 180.0, lon)
    return lon


def _scalar_or_array(x: np.ndarray) -> float | np.ndarray:
    import numpy as np

    return float(x) if np.ndim(x) == 0 else x


def ned_to_geodetic(origin: Geodetic, ned_m: ArrayLike) -> Geodetic:
    """Geodetic coordinates of NED offsets (shape (3,) or (..., 3), metres) from origin."""
    if isinstance(ned_m, tuple | list) and len(ned_m) == 3 and isinstance(origin.lat_deg, float):
        # One point (the agent's every telemetry message): plain floats, the same numbers.
        k_n, k_e = _scales_float(origin.lat_deg, origin.alt_m)
        n, e, d = (float(x) for x in ned_m)
        return Geodetic(
            float(origin.lat_deg + n / k_n),
            float(_wrap_lon_float(origin.lon_deg + e / k_e)),
            float(origin.alt_m - d),
        )
    import numpy as np

    ned = np.asarray(ned_m, dtype=float)
    if ned.shape[-1:] != (3,):
        raise ValueError(f"ned_m must have a last dimension of 3, got shape {ned.shape}")
    k_n, k_e = ned_scales(origin.lat_deg, origin.alt_m)
    lat = origin.lat_deg + ned[..., 0] / k_n
    lon = _wrap_lon_deg(origin.lon_deg + ned[..., 1] / k_e)
    alt = origin.alt_m - ned[..., 2]
    return Geodetic(_scalar_or_array(lat), _scalar_or_array(lon), _scalar_or_array(alt))


def geodetic_to_ned(
    origin: Geodetic, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike
) -> np.ndarray:
    """NED offsets (metres, shape (..., 3)) of geodetic points from origin; exact inverse."""
    import numpy as np

    k_n, k_e = ned_scales(origin.lat_deg, origin.alt_m)
    dlat = np.asarray(lat_deg, dtype=float) - origin.lat_deg
    dlon = _wrap_lon_deg(np.asarray(lon_deg, dtype=float) - origin.lon_deg)
    dalt = np.asarray(alt_m, dtype=float) - origin.alt_m
    dlat, dlon, dalt = np.broadcast_arrays(dlat, dlon, dalt)
    return np.stack([dlat * k_n, dlon * k_e, -dalt], axis=-1)


def geodetic_difference_ned(
    a: Geodetic, b: Geodetic, reference: Geodetic | None = None
) -> np.ndarray:
    """The NED vector from b to a (a - b), metres, in the tangent plane of `reference`.

    Default reference: the midpoint of a and b, which makes the result exactly antisymmetric.
    """
    import numpy as np

    a_lat, a_lon, a_alt = (np.asarray(v, dtype=float) for v in a)
    b_lat, b_lon, b_alt = (np.asarray(v, dtype=float) for v in b)
    if reference is None:
        ref_lat = (a_lat + b_lat) * 0.5
        ref_alt = (a_alt + b_alt) * 0.5
    else:
        ref_lat = np.asarray(reference.lat_deg, dtype=float)
        ref_alt = np.asarray(reference.alt_m, dtype=float)
    k_n, k_e = ned_scales(ref_lat, ref_alt)
    dlat = a_lat - b_lat
    dlon = _wrap_lon_deg(a_lon - b_lon)
    dalt = a_alt - b_alt
    dlat, dlon, dalt, k_n, k_e = np.broadcast_arrays(dlat, dlon, dalt, k_n, k_e)
    return np.stack([dlat * k_n, dlon * k_e, -dalt], axis=-1)


def difference_ned_m(a: Geodetic, b: Geodetic) -> tuple[float, float, float]:
    """geodetic_difference_ned(a, b) of two single points (midpoint reference) in plain floats:
    the same numbers, bit for bit, at a tenth of the cost (an agent's control tick)."""
    a_lat, a_lon, a_alt = float(a.lat_deg), float(a.lon_deg), float(a.alt_m)
    b_lat, b_lon, b_alt = float(b.lat_deg), float(b.lon_deg), float(b.alt_m)
    k_n, k_e = _scales_float((a_lat + b_lat) * 0.5, (a_alt + b_alt) * 0.5)
    return (a_lat - b_lat) * k_n, _wrap_lon_float(a_lon - b_lon) * k_e, -(a_alt - b_alt)


def to_ned_m(origin: Geodetic, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """geodetic_to_ned of one point in plain floats: the same numbers, bit for bit (an agent's
    origin estimate, once per GLOBAL_POSITION_INT)."""
    o_lat, o_lon, o_alt = float(origin.lat_deg), float(origin.lon_deg), float(origin.alt_m)
    k_n, k_e = _scales_float(o_lat, o_alt)
    dlat = float(lat_deg) - o_lat
    dlon = _wrap_lon_float(float(lon_deg) - o_lon)
    dalt = float(alt_m) - o_alt
    return dlat * k_n, dlon * k_e, -dalt
