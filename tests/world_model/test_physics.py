"""Eq. (1), (2), (4) and the assignment rules against independently computed numbers."""

import math

import numpy as np
import pytest

from world_model import physics
from world_model.scenario import ChannelConfig, LaserConfig, RotorConfig

ZENG_2019 = RotorConfig(
    blade_profile_power_w=79.86,
    induced_power_w=88.63,
    tip_speed_mps=120.0,
    mean_induced_velocity_mps=4.03,
    fuselage_drag_ratio=0.6,
    air_density_kgpm3=1.225,
    rotor_solidity=0.05,
    rotor_disc_area_m2=0.503,
)


def test_propulsion_power_table_iii():
    rotor = RotorConfig()
    assert float(physics.propulsion_power_w(0.0, rotor)) == pytest.approx(56.293, abs=1e-3)
    assert float(physics.propulsion_power_w(5.0, rotor)) == pytest.approx(48.317, abs=1e-3)
    v_e, p_min = physics.min_power_speed_mps(rotor)
    assert v_e == pytest.approx(10.41, abs=0.01)
    assert p_min == pytest.approx(40.555, abs=1e-3)


def test_propulsion_power_zeng_2019_constants():
    # P(0) = P0 + Pi = 168.49 W exactly (quoted elsewhere as 168.48 W after rounding)
    assert float(physics.propulsion_power_w(0.0, ZENG_2019)) == pytest.approx(79.86 + 88.63, abs=1e-9)
    assert float(physics.propulsion_power_w(0.0, ZENG_2019)) == pytest.approx(168.48, abs=0.015)
    v_e, p_min = physics.min_power_speed_mps(ZENG_2019)
    assert p_min == pytest.approx(126.0, abs=0.05)
    assert v_e == pytest.approx(10.2, abs=0.05)


def test_propulsion_power_is_batched_elementwise():
    rotor = RotorConfig()
    v = np.array([[0.0, 5.0], [10.0, 20.0]])
    p = physics.propulsion_power_w(v, rotor)
    assert p.shape == (2, 2)
    for idx in np.ndindex(2, 2):
        assert p[idx] == float(physics.propulsion_power_w(v[idx], rotor))


def test_laser_power_above_lbd():
    # P_L * eta * exp(-delta * H) = 1000 * 0.15 * exp(-8e-5)
    assert float(physics.laser_power_w(80.0, LaserConfig())) == pytest.approx(149.988, abs=1e-3)
    far = float(physics.laser_power_w(math.hypot(250.0, 80.0), LaserConfig()))
    assert far == pytest.approx(150.0 * math.exp(-1e-6 * math.hypot(250.0, 80.0)), rel=1e-12)


def test_los_probability_at_b1_elevation():
    # theta = b1 makes the exponent zero: P = 1 / (1 + b1)
    assert float(physics.los_probability(9.61, 9.61, 0.16)) == pytest.approx(1 / 10.61, rel=1e-12)
    assert float(physics.los_probability(90.0, 9.61, 0.16)) > 0.99


def test_rate_directly_below_uav_by_hand():
    ch = ChannelConfig()
    # h = 0: d = H = 80 m, elevation 90 deg
    p_los = 1 / (1 + 9.61 * math.exp(-0.16 * (90 - 9.61)))
    gain = p_los * 10**-0.1 + (1 - p_los) * 10**-2.0
    expected = 1e6 * math.log2(1 + 1e8 * 0.1 * gain / 80**2)
    assert float(physics.rate_bps(np.float64(0.0), 80.0, 0.1, ch)) == pytest.approx(expected, rel=1e-12)


def test_rate_uses_3d_distance_and_falls_with_distance():
    ch = ChannelConfig()
    h = np.linspace(0.0, 800.0, 400)
    r = physics.rate_bps(h, 80.0, 0.1, ch)
    assert np.all(np.isfinite(r))
    assert np.all(np.diff(r) < 0)


def test_communication_range_matches_rate_rule():
    ch = ChannelConfig()
    rng_m = physics.communication_range_m(80.0, 9.6e6, 1.0, 0.1, ch)
    assert 55.0 < rng_m < 70.0
    assert float(physics.rate_bps(np.float64(rng_m), 80.0, 0.1, ch)) >= 9.6e6
    assert float(physics.rate_bps(np.float64(rng_m + 1e-6), 80.0, 0.1, ch)) < 9.6e6
    h = np.random.default_rng(1).uniform(0, 200, 5000)
    assert np.array_equal(physics.rate_bps(h, 80.0, 0.1, ch) >= 9.6e6, h <= rng_m)
    assert physics.communication_range_m(80.0, 1e12, 1.0, 0.1, ch) == 0.0


def _beams(pos, sites, lbd_ids, active=None, radius=250.0, up=None):
    pos = np.asarray(pos, dtype=np.float64)[None]
    active = np.ones(pos.shape[:2], dtype=bool) if active is None else np.asarray(active)[None]
    ids = np.asarray(lbd_ids, dtype=np.int64)
    up = np.ones((1, int(ids.max()) + 1), dtype=bool) if up is None else np.asarray(up)[None]
    return physics.assign_beams(pos, active, np.asarray(sites, dtype=np.float64), radius, ids, up)


def test_one_beam_serves_the_first_uav_in_range():
    site, lbd, dist = _beams([[10, 0], [0, 5], [300, 0]], [[0, 0, 0]], [[7]])
    assert site.tolist() == [[0, -1, -1]]
    assert lbd.tolist() == [[7, -1, -1]]
    assert dist[0, 0] == pytest.approx(10.0)
    assert np.isinf(dist[0, 1]) and np.isinf(dist[0, 2])


def test_co_located_lbds_charge_one_uav_each():
    site, lbd, _ = _beams([[10, 0], [0, 5], [0, 0]], [[0, 0, 0]], [[3, 4]])
    assert site.tolist() == [[0, 0, -1]]
    assert lbd.tolist() == [[3, 4, -1]]


def test_nearest_site_with_a_free_beam_and_inactive_uavs():
    sites = [[0, 0, 0], [100, 0, 0]]
    site, lbd, _ = _beams([[90, 0], [80, 0], [60, 0]], sites, [[0], [1]], active=[True, True, False])
    # UAV 0 takes site 1 (nearest), UAV 1 finds site 1 full and takes site 0, UAV 2 is dead
    assert site.tolist() == [[1, 0, -1]]
    assert lbd.tolist() == [[1, 0, -1]]


def test_separation_violations():
    pos = np.array([[[0, 0], [0.5, 0], [10, 0]], [[0, 0], [0.5, 0], [10, 0]]], dtype=np.float64)
    alive = np.array([[True, True, True], [True, False, True]])
    out = physics.separation_violations(pos, alive, 1.0)
    assert out.tolist() == [[True, True, False], [False, False, False]]


def test_inside_area():
    c = np.zeros(2)
    pts = np.array([[500.0, 0.0], [500.0001, 0.0], [300.0, 400.0]])
    assert physics.inside_area(pts, c, 500.0).tolist() == [True, False, True]


def test_worst_wind_power_is_the_highest_over_every_heading():
    """Independent: fly ground speed v in every heading (3600) through a wind w, take eq. (4) at the
    airspeed |v u - w| and keep the highest."""
    rotor = RotorConfig()
    heading = np.linspace(0.0, 2 * np.pi, 3600, endpoint=False)
    for v, w in ((5.0, 0.0), (5.0, 3.0), (5.0, 6.0), (5.0, 14.0), (12.0, 4.0)):
        air = np.hypot(v * np.cos(heading) - w, v * np.sin(heading))
        brute = float(np.max(physics.propulsion_power_w(air, rotor)))
        got = physics.worst_wind_power_w(v, w, rotor)
        assert got >= brute - 1e-9 and got == pytest.approx(brute, rel=1e-5)
    assert physics.worst_wind_power_w(5.0, 0.0, rotor) == float(physics.propulsion_power_w(5.0, rotor))
    # Table III rotor: a tailwind of 6 m/s leaves 1 m/s of airspeed, near hover: ~16 % above P(5)
    assert physics.worst_wind_power_w(5.0, 6.0, rotor) == pytest.approx(float(physics.propulsion_power_w(1.0, rotor)))
