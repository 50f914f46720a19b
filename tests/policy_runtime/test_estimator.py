"""The Kalman filter: model matrices, noise reduction, gating, battery smoothing, bad config."""

import math

import numpy as np
import pytest

from policy_runtime.estimator import EstimatorConfig, UavEstimator, constant_velocity_matrices


def test_constant_velocity_model_matrices():
    F, Q = constant_velocity_matrices(0.5, 2.0)
    assert F.tolist() == [[1, 0, 0.5, 0], [0, 1, 0, 0.5], [0, 0, 1, 0], [0, 0, 0, 1]]
    q = 4.0  # sigma^2
    want = q * np.array(
        [[0.5**3 / 3, 0, 0.5**2 / 2, 0], [0, 0.5**3 / 3, 0, 0.5**2 / 2], [0.5**2 / 2, 0, 0.5, 0], [0, 0.5**2 / 2, 0, 0.5]]
    )
    np.testing.assert_allclose(Q, want, rtol=1e-12)
    F1, Q1 = constant_velocity_matrices(2.0, 1.0, dims=1)
    assert F1.tolist() == [[1, 2], [0, 1]]
    np.testing.assert_allclose(Q1, [[8 / 3, 2], [2, 2]], rtol=1e-12)


def _track(n=600, dt=0.1, seed=0, sigma=2.0):
    """A vehicle flying 5 m/s legs that turn by 45 degrees every second (like the policy)."""
    rng = np.random.default_rng(seed)
    heading = rng.integers(0, 8, n // 10 + 1) * np.pi / 4
    vel = 5.0 * np.stack([np.cos(heading), np.sin(heading)], 1).repeat(10, 0)[:n]
    pos = np.cumsum(vel * dt, 0)
    return np.arange(1, n + 1) * dt, pos, pos + rng.normal(0, sigma, pos.shape)


def test_filter_reduces_gps_noise_on_a_manoeuvring_track():
    t, truth, fixes = _track()
    est = UavEstimator(EstimatorConfig(fix_sigma_m=2.0))
    errs = []
    for ti, z, p in zip(t, fixes, truth, strict=True):
        assert est.fix(ti, z)
        errs.append(est.position()[0] - p)
    errs = np.array(errs[50:])
    raw = fixes[50:] - truth[50:]

    def rmse(e):
        return math.sqrt((e**2).sum(1).mean())

    assert rmse(raw) == pytest.approx(2.0 * math.sqrt(2), rel=0.1)
    assert rmse(errs) < 0.6 * rmse(raw)
    # the velocity estimate is usable too (5 m/s legs)
    assert np.hypot(*est.position()[1]) == pytest.approx(5.0, abs=1.5)


def test_noise_free_fixes_pass_through_exactly():
    est = UavEstimator(EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0))
    for k, p in enumerate([[0, 0], [5, 0], [5, 5], [1.5, 8.25]]):
        est.fix(float(k), p)
        np.testing.assert_allclose(est.position()[0], p, atol=1e-9)
        est.battery(float(k), 18000.0 - 40.0 * k**2)
        assert est.energy_j() == pytest.approx(18000.0 - 40.0 * k**2, abs=1e-6)


def test_gate_refuses_nan_out_of_order_and_impossible_jumps_then_reinitialises():
    est = UavEstimator(EstimatorConfig(fix_sigma_m=2.0, max_speed_mps=15.0, reinit_after_rejects=3))
    assert est.fix(0.0, [0.0, 0.0]) and est.fix(1.0, [5.0, 0.0])
    assert not est.fix(2.0, [np.nan, 0.0])
    assert not est.fix(0.5, [2.0, 0.0])  # older than the state
    assert not est.fix(2.0, [500.0, 0.0])  # 495 m in 1 s
    assert est.rejected == 3 and est.rejected_total == 3
    assert est.position()[0][0] < 20  # the jump did not move the estimate
    # a third (by config) consecutive impossible fix is believed: the filter restarts there
    est2 = UavEstimator(EstimatorConfig(reinit_after_rejects=3))
    est2.fix(0.0, [0.0, 0.0])
    assert [est2.fix(1.0 + 0.1 * k, [800.0, 0.0]) for k in range(3)] == [False, False, True]
    np.testing.assert_allclose(est2.position()[0], [800.0, 0.0])
    # between fixes it predicts along the velocity
    est3 = UavEstimator(EstimatorConfig(fix_sigma_m=0.0))
    est3.fix(0.0, [0.0, 0.0], vel_mps=[5.0, 0.0])
    est3.fix(1.0, [5.0, 0.0], vel_mps=[5.0, 0.0])
    np.testing.assert_allclose(est3.position(1.4)[0], [7.0, 0.0], atol=1e-6)


def test_battery_smoothing_and_bad_readings():
    rng = np.random.default_rng(1)
    est = UavEstimator(EstimatorConfig(battery_sigma_j=300.0))
    t = np.arange(0, 200.0, 1.0)
    truth = 20000.0 - 48.3 * t
    noisy = truth + rng.normal(0, 300.0, len(t))
    errs = []
    for ti, e, z in zip(t, truth, noisy, strict=True):
        est.battery(ti, z)
        errs.append(est.energy_j() - e)
    assert np.sqrt(np.mean(np.square(errs[50:]))) < 0.5 * 300.0
    assert est.energy_j(t[-1] + 10) == pytest.approx(truth[-1] - 483.0, abs=200)  # follows the trend
    assert not est.battery(300.0, float("nan")) and not est.battery(300.0, -5.0) and not est.battery(1.0, 100.0)
    assert math.isnan(UavEstimator().energy_j())


def test_bad_estimator_config_names_the_field():
    with pytest.raises(ValueError, match=r"estimator.fix_sigma_m = -1.0: must be a finite value >= 0"):
        UavEstimator(EstimatorConfig(fix_sigma_m=-1.0))
    with pytest.raises(ValueError, match=r"estimator.max_speed_mps = 0.0"):
        EstimatorConfig(max_speed_mps=0.0).validate()
    with pytest.raises(ValueError, match="reinit_after_rejects"):
        EstimatorConfig(reinit_after_rejects=0).validate()
