"""`swarm sim`: the paper's numbers (docs/paper-notes.md items 2, 3, 7 and the sampled-loop
table)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from swarm.commands.sim import main
from swarm.formation.design import fit_rigid_motion
from swarm.formation.scaling import ds_of_t, scale_of_t
from swarm.formation.scenario import bundled, load_scenario
from swarm.formation.sim import SimResult, simulate
from swarm.messages import DesignRecord, TruthFrame, decode

W_PAPER_RAD_S = 1 / 7.5


@pytest.fixture(scope="module")
def paper():
    return load_scenario(bundled("paper_square.toml"))


@pytest.fixture(scope="module")
def paper_continuous(paper) -> SimResult:
    return simulate(paper, "continuous")


def angular_velocity_2d(result: SimResult) -> np.ndarray:
    """sum r_i x v_i / sum |r_i|^2 about the centroid, per sample: the formation's spin rate."""
    r = result.positions_m - result.positions_m.mean(axis=1, keepdims=True)
    v = result.velocities_m_s - result.velocities_m_s.mean(axis=1, keepdims=True)
    cross = r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]
    return cross.sum(axis=1) / np.sum(r**2, axis=(1, 2))


def test_result_shapes(paper_continuous):
    r = paper_continuous
    assert r.times_s.shape == (20 * 50 + 1,) and r.times_s[-1] == 20.0
    assert r.positions_m.shape == r.velocities_m_s.shape == (1001, 4, 2)
    assert np.array_equal(r.positions_m[0], r.scenario.initial_positions_m)


def test_continuous_time_converges(paper_continuous):
    e = np.abs(paper_continuous.errors_m())
    assert e[0].max() > 1.0  # it really starts perturbed
    assert paper_continuous.steady_state_max_abs_error_m() < 1e-6
    assert e[paper_continuous.times_s >= 10.0].max() < 1e-8  # docs/paper-notes.md item 2


def test_angular_velocity_is_w_over_scale(paper_continuous):
    r = paper_continuous
    steady = r.times_s >= 10.0
    measured = angular_velocity_2d(r)[steady]
    expected = W_PAPER_RAD_S / np.asarray(
        scale_of_t(r.scenario.scaling, r.times_s[steady])
    )  # docs/paper-notes.md item 7
    assert np.max(np.abs(measured / expected - 1.0)) < 0.005
    assert measured.mean() > 0  # from axis 1 toward axis 2


def test_scaled_square_follows_d_of_t(paper_continuous):
    r = paper_continuous
    steady = r.times_s >= 10.0
    z = r.positions_m[:, r.scenario.edges[:, 0]] - r.positions_m[:, r.scenario.edges[:, 1]]
    lengths = np.linalg.norm(z, axis=2)[steady]
    sides = lengths[:, [0, 1, 3, 4]]
    want = 15.0 * np.asarray(scale_of_t(r.scenario.scaling, r.times_s[steady]))
    assert np.allclose(sides, want[:, None], atol=1e-6)
    assert sides.min() == pytest.approx(15 - 4, abs=0.01) and sides.max() == pytest.approx(
        15 + 4, abs=0.01
    )
    assert np.allclose(lengths[:, 2], np.sqrt(2) * want, atol=1e-6)  # still a square
    centroid = r.positions_m[steady].mean(axis=1)
    assert np.ptp(centroid, axis=0).max() < 1e-6  # spins about a fixed centroid


def test_compensated_rotation_keeps_w(paper):
    r = simulate(replace(paper, compensate_rotation=True), "continuous", duration_s=12.0)
    measured = angular_velocity_2d(r)[r.times_s >= 6.0]
    assert np.max(np.abs(measured / W_PAPER_RAD_S - 1.0)) < 0.005


def test_sampled_numbers_of_the_notes(paper):
    # docs/paper-notes.md evaluates the law at the tick (hold_lead 0).
    fresh = simulate(paper, "sampled", hold_lead=0.0)
    stale = simulate(paper, "sampled", measurement_age_s=0.02)
    fresh_e = fresh.steady_state_max_abs_error_m(10.0)
    stale_e = stale.steady_state_max_abs_error_m(10.0)
    assert 0.006 < fresh_e < 0.012  # docs/paper-notes.md: 0.009 m
    assert 0.15 < stale_e < 0.21  # docs/paper-notes.md: 0.18 m
    # the zero-order hold: the command is constant between 50 Hz ticks
    assert np.allclose(np.diff(fresh.positions_m[:3], axis=0)[0], fresh.velocities_m_s[0] * 0.02)


def test_evaluating_the_law_mid_hold_takes_the_hold_error_to_second_order(paper):
    """The scenario default (agents.hold_lead = 0.5): the law evaluated at the middle of the
    period the vehicle flies the command (positions extrapolated there with the velocity being
    flown), as the agents do. The error falls ~4x at 50 Hz and ~4x again per halved period (second
    order), where the tick-time hold falls ~2x (first order)."""
    assert paper.hold_lead == 0.5
    errors = {}
    for lead in (0.0, 0.5):
        for rate in (50.0, 100.0):
            r = simulate(paper, "sampled", rate_hz=rate, hold_lead=lead)
            errors[lead, rate] = r.steady_state_max_abs_error_m(10.0)
    print(errors)
    assert errors[0.5, 50.0] < errors[0.0, 50.0] / 3
    assert 1.7 < errors[0.0, 50.0] / errors[0.0, 100.0] < 2.3
    assert errors[0.5, 50.0] / errors[0.5, 100.0] > 3.0
    mid = simulate(paper, "sampled")
    measured = angular_velocity_2d(mid)[mid.times_s >= 10.0]
    expected = W_PAPER_RAD_S / np.asarray(scale_of_t(paper.scaling, mid.times_s[mid.times_s >= 10.0]))
    assert abs(np.mean(measured) / np.mean(expected) - 1.0) < 1e-3


def test_tetrahedron_translates_spins_and_scales():
    scn = load_scenario(bundled("tetrahedron_3d.toml"))
    r = simulate(scn, "continuous")
    assert r.steady_state_max_abs_error_m() < 1e-6
    for k in np.flatnonzero(r.times_s >= 15.0)[::50]:
        motion = fit_rigid_motion(r.positions_m[k], r.velocities_m_s[k])
        t_s = r.times_s[k]
        assert motion.residual_m_s < 1e-6
        # compensated rotation: |w| stays 0.1 rad/s; the translation does not scale with the shape
        assert np.linalg.norm(motion.angular_velocity_rad_s) == pytest.approx(0.1, rel=0.005)
        assert np.linalg.norm(motion.velocity_m_s) == pytest.approx(np.hypot(0.5, 0.2), rel=0.005)
        rate = float(ds_of_t(scn.scaling, t_s)) / float(scale_of_t(scn.scaling, t_s))
        assert motion.scale_rate_1_s == pytest.approx(rate, abs=1e-6)


def test_sim_writes_the_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert main([str(bundled("paper_square.toml")), "--out", str(out), "--duration", "8"]) == 0
    assert "steady-state max |e|" in capsys.readouterr().out
    assert {"run.mcap", "report.json", "formation.png", "logs"} <= {p.name for p in out.iterdir()}
    report = json.loads((out / "report.json").read_text())
    assert report["scenario"] == "paper-square" and report["agents"] == 4
    assert report["formation"]["steady_state_max_abs_error_m"] < 1e-6
    from swarm.recording.mcap_io import iter_records

    truth = [
        decode(r.data, TruthFrame)
        for r in iter_records(out / "run.mcap", ["swarm/sim/plant/truth"])
    ]
    designs = [
        decode(r.data, DesignRecord)
        for r in iter_records(out / "run.mcap", ["swarm/sim/ground/design"])
    ]
    assert len(truth) == 8 * 50 + 1 and len(designs) == 1
    assert [f.t for f in truth[:3]] == [0.0, 0.02, 0.04]
    assert truth[1].stamp_ns - truth[0].stamp_ns == 20_000_000
    first = truth[0].vehicles
    assert [v.id for v in first] == [1, 2, 3, 4]
    scn = load_scenario(bundled("paper_square.toml"))
    assert np.allclose([v.position[:2] for v in first], scn.initial_positions_m)  # north, east
    assert all(v.position[2] == -10.0 and v.velocity[2] == 0.0 for v in first)  # 2D at -altitude
    assert np.allclose([v.yaw for v in first], scn.headings_rad)
    assert designs[0].angular_velocity == pytest.approx(W_PAPER_RAD_S)


def test_sim_refuses_bad_options(tmp_path, capsys):
    args = [str(bundled("paper_square.toml")), "--out", str(tmp_path / "x")]
    assert main(args + ["--measurement-age", "0.02"]) == 2
    assert "--mode sampled" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.toml")]) == 2


def test_the_hold_lead_is_reduced_where_it_would_destabilise_the_sampled_loop():
    """With lead l a mode with a = T c lambda is stable only for a < 2 / (1 + 2 l): the
    20-agent file at 20 Hz (a = 1.5) diverges with the asked 0.5 and converges with the lead
    the scenario actually uses (0 there); at 50 Hz (a = 0.6) the lead is only trimmed."""
    base = load_scenario(bundled("henneberg_20.toml"))
    slow = replace(base, rate_hz=20.0, loop_gain=base.loop_gain * 50.0 / 20.0)
    assert slow.loop_gain == pytest.approx(1.497, abs=1e-3)
    assert slow.effective_hold_lead == 0.0
    assert base.effective_hold_lead == pytest.approx((1 / base.loop_gain - 1) / 2)
    asked = simulate(slow, "sampled", duration_s=20.0, hold_lead=0.5)
    used = simulate(slow, "sampled", duration_s=20.0)
    print(asked.steady_state_max_abs_error_m(), used.steady_state_max_abs_error_m())
    assert not asked.steady_state_max_abs_error_m() < 1.0  # diverged (or nan)
    assert used.steady_state_max_abs_error_m() < 0.1
