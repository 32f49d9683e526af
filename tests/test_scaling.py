"""Scaling signals s(t) (swarm/scaling.py): values, derivatives, refusal, ramp smoothness."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.errors import ScalingError
from swarm.formation.scaling import (
    ds_of_t,
    min_scale,
    rotation_factor,
    s_of_t,
    scale_of_t,
    validate,
)
from swarm.messages import ScalingConstantRate, ScalingNone, ScalingRamp, ScalingSine

SPECS = [
    ScalingNone(),
    ScalingConstantRate(rate=0.02),
    ScalingSine(amplitude=0.26667, omega=1.5),
    ScalingRamp(scale_to=1.5, start_s=2.0, duration_s=4.0),
]


def test_values():
    t = np.linspace(0, 20, 101)
    assert np.all(s_of_t(SPECS[0], t) == 0.0)
    assert np.allclose(s_of_t(SPECS[1], t), 0.02 * t)
    assert np.allclose(s_of_t(SPECS[2], t), 0.26667 * np.sin(1.5 * t))
    assert np.allclose(ds_of_t(SPECS[2], t), 0.26667 * 1.5 * np.cos(1.5 * t))
    assert np.allclose(scale_of_t(SPECS[2], t), 1 + 0.26667 * np.sin(1.5 * t))
    ramp = SPECS[3]
    assert (
        s_of_t(ramp, 1.0) == 0.0
        and s_of_t(ramp, 4.0) == pytest.approx(0.25)
        and s_of_t(ramp, 7.0) == pytest.approx(0.5)
    )


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: type(s).__name__)
def test_s_starts_at_zero_and_ds_is_its_derivative(spec):
    assert float(s_of_t(spec, 0.0)) == 0.0
    t = np.linspace(0.01, 19.99, 2001)
    h = 1e-5
    numeric = (np.asarray(s_of_t(spec, t + h)) - np.asarray(s_of_t(spec, t - h))) / (2 * h)
    assert np.allclose(ds_of_t(spec, t), numeric, atol=1e-6)


def test_before_start_the_signal_is_held():
    sine = SPECS[2]
    assert float(s_of_t(sine, -3.0)) == 0.0 and float(ds_of_t(sine, -3.0)) == 0.0


def test_ramp_is_smooth_at_both_ends():
    ramp = SPECS[3]
    start, end = ramp.start_s, ramp.start_s + ramp.duration_s
    for edge_s in (start, end):
        assert float(ds_of_t(ramp, edge_s - 1e-9)) == pytest.approx(0.0, abs=1e-6)
        assert float(ds_of_t(ramp, edge_s + 1e-9)) == pytest.approx(0.0, abs=1e-6)
        assert float(s_of_t(ramp, edge_s + 1e-9)) == pytest.approx(
            float(s_of_t(ramp, edge_s - 1e-9)), abs=1e-8
        )
    t = np.linspace(0, 10, 10_001)
    s = np.asarray(s_of_t(ramp, t))
    assert np.all(np.diff(s) >= -1e-15)  # monotone
    ds = np.asarray(ds_of_t(ramp, t))
    assert np.max(np.abs(np.diff(ds))) < 1e-3  # no jump in s' anywhere (C^1)
    assert np.trapezoid(ds, t) == pytest.approx(0.5, abs=1e-6)  # integrates to to - from
    assert float(np.max(ds)) == pytest.approx(1.5 * 0.5 / 4.0)  # smoothstep peak at mid-window


def test_refuses_non_positive_distances_on_the_horizon():
    with pytest.raises(ScalingError, match=r"1 \+ s\(t\) = -0.2 at t = 9.425"):
        validate(ScalingSine(amplitude=1.2, omega=0.5), 20.0)
    validate(ScalingSine(amplitude=1.2, omega=0.5), 6.0)  # s < 0 only after t = 2 pi: fine
    with pytest.raises(ScalingError, match="non-positive"):
        validate(ScalingConstantRate(rate=-0.1), 20.0)
    validate(ScalingConstantRate(rate=-0.1), 9.0)
    with pytest.raises(ScalingError, match="non-positive"):
        validate(ScalingRamp(scale_to=0.0, duration_s=1.0), 5.0)
    with pytest.raises(ScalingError, match="scaling.duration_s"):
        validate(ScalingRamp(scale_to=2.0, duration_s=0.0), 5.0)
    with pytest.raises(ScalingError, match="scaling.amplitude"):
        validate(ScalingSine(amplitude=float("nan"), omega=1.0), 5.0)
    validate(SPECS[2], 20.0)  # the paper's signal: 1 + s >= 0.733


def test_min_scale_is_exact_for_the_paper_signal():
    lowest, at_s = min_scale(SPECS[2], 20.0)
    assert lowest == pytest.approx(1 - 0.26667, abs=1e-12)
    assert at_s == pytest.approx(3 * np.pi / 2 / 1.5)


def test_rotation_factor_compensates_the_scale():
    sine = SPECS[2]
    assert rotation_factor(sine, 1.0, compensated=False) == 1.0
    assert rotation_factor(sine, 1.0, compensated=True) == pytest.approx(1 + 0.26667 * np.sin(1.5))
