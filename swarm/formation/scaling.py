"""Scaling signals s(t): d_k(t) = (1 + s(t)) d_k*, mu_s(t) = s'(t) * sigma.

Pure functions of time (seconds since the mission's t0). `validate` refuses any signal with
1 + s(t) <= 0 on the run's horizon (docs/paper-notes.md item 8).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from swarm.errors import ScalingError
from swarm.messages import (
    ScalingConstantRate,
    ScalingNone,
    ScalingRamp,
    ScalingSine,
    ScalingSpec,
)

if TYPE_CHECKING:
    import numpy as np

__all__ = ["s_of_t", "ds_of_t", "scale_of_t", "rotation_factor", "validate", "min_scale"]


def s_of_t(spec: ScalingSpec, t: float | np.ndarray) -> float | np.ndarray:
    """s(t) (dimensionless). Before t = 0 the signal is held at s(0)."""
    if isinstance(t, float | int):
        return _s_float(spec, max(float(t), 0.0))
    import numpy as np  # arrays of instants (the simulator, the reports): an agent asks for one

    t = np.maximum(t, 0.0)
    match spec:
        case ScalingNone():
            return t * 0.0
        case ScalingConstantRate(rate=rate):
            return rate * t
        case ScalingSine(amplitude=a, omega=w):
            return a * np.sin(w * t)
        case ScalingRamp():
            tau = np.clip((t - spec.start_s) / spec.duration_s, 0.0, 1.0)
            h = tau * tau * (3.0 - 2.0 * tau)
            return (spec.scale_from - 1.0) + (spec.scale_to - spec.scale_from) * h
    raise ScalingError(f"unknown scaling signal {spec!r}")


def ds_of_t(spec: ScalingSpec, t: float | np.ndarray) -> float | np.ndarray:
    """s'(t) in 1/s (zero before t = 0)."""
    if isinstance(t, float | int):
        return _ds_float(spec, float(t)) if t >= 0.0 else 0.0
    import numpy as np

    t_arr = np.asarray(t, dtype=float)
    active = t_arr >= 0.0
    tc = np.maximum(t_arr, 0.0)
    match spec:
        case ScalingNone():
            out = tc * 0.0
        case ScalingConstantRate(rate=rate):
            out = tc * 0.0 + rate
        case ScalingSine(amplitude=a, omega=w):
            out = a * w * np.cos(w * tc)
        case ScalingRamp():
            tau = (tc - spec.start_s) / spec.duration_s
            inside = (tau > 0.0) & (tau < 1.0)
            dh = 6.0 * tau * (1.0 - tau) / spec.duration_s
            out = np.where(inside, (spec.scale_to - spec.scale_from) * dh, 0.0)
        case _:
            raise ScalingError(f"unknown scaling signal {spec!r}")
    out = np.where(active, out, 0.0)
    return float(out) if np.ndim(out) == 0 else out


# One instant in plain floats (an agent's control tick): the same operations in the same order
# as the array versions above, so the same numbers (tests/test_scaling.py).


def _s_float(spec: ScalingSpec, t: float) -> float:
    match spec:
        case ScalingNone():
            return t * 0.0
        case ScalingConstantRate(rate=rate):
            return rate * t
        case ScalingSine(amplitude=a, omega=w):
            return a * math.sin(w * t)
        case ScalingRamp():
            tau = min(max((t - spec.start_s) / spec.duration_s, 0.0), 1.0)
            h = tau * tau * (3.0 - 2.0 * tau)
            return (spec.scale_from - 1.0) + (spec.scale_to - spec.scale_from) * h
    raise ScalingError(f"unknown scaling signal {spec!r}")


def _ds_float(spec: ScalingSpec, tc: float) -> float:
    match spec:
        case ScalingNone():
            return tc * 0.0
        case ScalingConstantRate(rate=rate):
            return tc * 0.0 + rate
        case ScalingSine(amplitude=a, omega=w):
            return a * w * math.cos(w * tc)
        case ScalingRamp():
            tau = (tc - spec.start_s) / spec.duration_s
            if not 0.0 < tau < 1.0:
                return 0.0
            return (spec.scale_to - spec.scale_from) * (6.0 * tau * (1.0 - tau) / spec.duration_s)
    raise ScalingError(f"unknown scaling signal {spec!r}")


def scale_of_t(spec: ScalingSpec, t: float | np.ndarray) -> float | np.ndarray:
    """1 + s(t): the factor applied to every d_k*."""
    return 1.0 + s_of_t(spec, t)


def rotation_factor(spec: ScalingSpec, t: float, compensated: bool) -> float:
    """Multiplier of mu_omega: (1 + s(t)) keeps the angular velocity constant
    (docs/paper-notes.md item 7)."""
    return float(scale_of_t(spec, t)) if compensated else 1.0


def min_scale(spec: ScalingSpec, horizon_s: float) -> tuple[float, float]:
    """(min over [0, horizon] of 1 + s(t), the time it is reached), exactly."""
    candidates = [0.0, max(horizon_s, 0.0)]
    if isinstance(spec, ScalingSine) and spec.omega != 0.0:
        w = abs(spec.omega)
        k = 0
        while True:
            tc = (math.pi / 2 + k * math.pi) / w
            if tc > horizon_s or k > 100_000:
                break
            candidates.append(tc)
            k += 1
    if isinstance(spec, ScalingRamp):
        candidates += [spec.start_s, spec.start_s + spec.duration_s]
    candidates = [c for c in candidates if 0.0 <= c <= max(horizon_s, 0.0)]
    values = [float(scale_of_t(spec, c)) for c in candidates]
    i = _argmin(values)
    return values[i], candidates[i]


def _argmin(values: list[float]) -> int:
    # numpy's argmin of a list in plain floats: the first minimum, or the first NaN.
    best = 0
    for i, v in enumerate(values):
        if math.isnan(v):
            return i
        if v < values[best]:
            best = i
    return best


def validate(spec: ScalingSpec, horizon_s: float) -> None:
    """Raise ScalingError unless 1 + s(t) > 0 on [0, horizon_s] and the parameters are sane."""
    for name in ("rate", "amplitude", "omega", "scale_from", "scale_to", "start_s", "duration_s"):
        value = getattr(spec, name, None)
        if value is not None and not math.isfinite(value):
            raise ScalingError(f"scaling.{_key(name)} = {value} is not a finite number")
    if isinstance(spec, ScalingRamp):
        if spec.duration_s <= 0:
            raise ScalingError(f"scaling.duration_s = {spec.duration_s} must be > 0")
        if spec.start_s < 0:
            raise ScalingError(f"scaling.start_s = {spec.start_s} must be >= 0")
    lowest, at = min_scale(spec, horizon_s)
    if lowest <= 0.0:
        raise ScalingError(
            f"scaling signal makes distances non-positive: 1 + s(t) = {lowest:.4g} at t = {at:.3f} s"
            f" (horizon {horizon_s:g} s)"
        )


def _key(name: str) -> str:
    return {"scale_from": "from", "scale_to": "to"}.get(name, name)
