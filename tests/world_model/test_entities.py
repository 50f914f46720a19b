"""The fleet policy's entity encoder: features against hand-computed values, shapes and errors."""

import numpy as np
import pytest

from world_model.entities import (
    AGE_SCALE_S,
    MATE_FEATURES,
    OWN_FEATURES,
    SENSOR_FEATURES,
    EntityInputs,
    encode_entities,
    encode_tour_rank,
    tour_positions,
)


def _inputs(**over):
    d = dict(
        uav_pos_m=np.array([[[0.0, 0.0], [100.0, 0.0], [0.0, 300.0]]]),
        uav_energy_j=np.array([[10000.0, 20000.0, 5000.0]]),
        uav_alive=np.array([[True, True, False]]),
        slot=np.array([150]),
        sensor_pos_m=np.array([[[50.0, 0.0], [0.0, -200.0], [300.0, 0.0], [-100.0, 100.0]]]),
        sensor_age_s=np.array([[30.0, 60.0, 90.0, 0.0]]),
        sensor_ok=np.array([[True, True, True, False]]),
        tour_pos=np.array([[0.0, 0.25, 0.5, 0.75]]),
        tour_len_m=np.array([2000.0]),
        last_sensor=np.array([[1, -1, 3]]),
        target_pos_m=np.array([[[300.0, 0.0], [300.0, 0.0], [0.0, 0.0]]]),
        target_sensor=np.array([[2, 2, 0]]),
        charging=np.array([[False, True, False]]),
        spare_j=np.array([[3000.0, 9000.0, 0.0]]),
        allowed=np.ones((1, 3, 4), dtype=bool),
        entry_sensor=np.array([[-1, 2, -1]]),
        open_mask=np.array([[[True, True, True, False]] * 3]),
        center_m=np.zeros(2),
        area_radius_m=500.0,
        site_xy_m=np.zeros((1, 2)),
        home_radius_m=240.0,
        capacity_j=30000.0,
        episode_slots=600,
    )
    d.update(over)
    return d


def test_features_equal_hand_computed_values():
    out = encode_entities(EntityInputs(**_inputs()))
    own, s, m = out["own"], out["sensors"], out["mates"]
    assert own.shape == (1, 3, len(OWN_FEATURES)) and s.shape == (1, 3, 4, len(SENSOR_FEATURES))
    assert m.shape == (1, 3, 2, len(MATE_FEATURES))
    o = dict(zip(OWN_FEATURES, own[0, 1], strict=True))
    assert o["x"] == pytest.approx(0.2) and o["energy"] == pytest.approx(2 / 3) and o["time"] == 0.25
    assert o["charging"] == 1.0 and o["home_dist"] == pytest.approx((100 - 240) / 500)
    assert o["spare"] == pytest.approx(0.3) and o["inside_home"] == 1.0 and o["fleet"] == pytest.approx(2 / 8)
    f = {k: s[0, 0, :, i] for i, k in enumerate(SENSOR_FEATURES)}  # UAV 0's view
    np.testing.assert_allclose(f["dist"], np.array([50, 200, 300, np.hypot(100, 100)]) / 500, rtol=1e-6)
    np.testing.assert_allclose(f["age"], np.array([30, 60, 90, 0]) / AGE_SCALE_S, rtol=1e-6)
    # lead = distance of the nearest *alive* teammate (UAV 1; UAV 2 is dead) minus my distance
    d1 = np.hypot(*(np.array([[50, 0], [0, -200], [300, 0], [-100, 100]]) - [100, 0]).T)
    d0 = np.array([50, 200, 300, np.hypot(100, 100)])
    np.testing.assert_allclose(f["lead"], (d1 - d0) / 500, rtol=1e-5)
    # tour ahead from my last sensor (1, at 0.25): (pos - 0.25) mod 1
    np.testing.assert_allclose(f["tour_ahead"], [0.75, 0.0, 0.25, 0.5], atol=1e-6)
    np.testing.assert_allclose(f["tour_ahead_r"], np.array([0.75, 0.0, 0.25, 0.5]) * 2000 / 500, atol=1e-5)
    # teammates heading to each sensor: UAV 1 -> sensor 2 (UAV 2 is dead, its claim does not count)
    assert f["claimed"].tolist() == [0.0, 0.0, 1.0, 0.0]
    assert s[0, 1, 2, SENSOR_FEATURES.index("claimed")] == 1.0  # UAV 0 also heads there
    assert f["inside_home"].tolist() == [1.0, 1.0, 0.0, 1.0]
    assert f["entry"].tolist() == [0.0, 0.0, 0.0, 0.0]
    # UAV 0 from sensor 1: the open sensors ahead are sensor 2 (0.25 ahead; that UAV 1 heads there
    # too does not matter), sensor 0 (0.75) and sensor 1 itself (reached last: a full lap); sensor 3
    # is not open -> rank 1.0
    np.testing.assert_allclose(f["tour_rank"], [0.1, 0.2, 0.0, 1.0])
    assert s[0, 1, :, SENSOR_FEATURES.index("entry")].tolist() == [0.0, 0.0, 1.0, 0.0]
    assert out["sensor_mask"][0, 0].tolist() == [True, True, True, False]
    # UAV 0's mates: UAV 1 then UAV 2 (dead: masked)
    mt = dict(zip(MATE_FEATURES, m[0, 0, 0], strict=True))
    assert mt["dx"] == pytest.approx(0.2) and mt["target_dx"] == pytest.approx(0.6)
    # UAV 1 has no last sensor: its entry (sensor 2, tour 0.5) stands in; 0.5 - 0.25
    assert mt["tour_ahead"] == pytest.approx(0.25)
    # seen from UAV 1: UAV 2 (dead, but still encoded) reached sensor 3 last (tour 0.75); UAV 1 is at 0.5
    assert m[0, 1, 1, MATE_FEATURES.index("tour_ahead")] == pytest.approx((0.75 - 0.5) % 1.0)
    assert out["mate_mask"][0, 0].tolist() == [True, False]


def test_features_scale_with_the_area():
    a = encode_entities(EntityInputs(**_inputs()))
    scaled = _inputs()
    for k in ("uav_pos_m", "sensor_pos_m", "target_pos_m"):
        scaled[k] = scaled[k] * 1.4
    scaled.update(area_radius_m=700.0, home_radius_m=240.0 * 1.4, tour_len_m=scaled["tour_len_m"] * 1.4)
    b = encode_entities(EntityInputs(**scaled))
    for k in ("sensors", "mates"):
        np.testing.assert_allclose(a[k], b[k], atol=1e-6)


def _random_fleet(rng, B: int, U: int, S: int) -> dict:
    return dict(
        uav_pos_m=rng.uniform(-500, 500, (B, U, 2)),
        uav_energy_j=rng.uniform(0, 3e4, (B, U)),
        uav_alive=rng.random((B, U)) < 0.8,
        slot=rng.integers(0, 600, B),
        sensor_pos_m=rng.uniform(-500, 500, (B, S, 2)),
        sensor_age_s=rng.uniform(0, 400, (B, S)),
        sensor_ok=rng.random((B, S)) < 0.9,
        tour_pos=rng.random((B, S)),
        tour_len_m=rng.uniform(2e3, 5e3, B),
        last_sensor=rng.integers(-1, S, (B, U)),
        target_pos_m=rng.uniform(-500, 500, (B, U, 2)),
        target_sensor=rng.integers(-1, S, (B, U)),
        charging=rng.random((B, U)) < 0.3,
        spare_j=rng.uniform(0, 2e4, (B, U)),
        allowed=rng.random((B, U, S)) < 0.7,
        entry_sensor=rng.integers(-1, S, (B, U)),
        open_mask=rng.random((B, U, S)) < 0.8,
        center_m=np.zeros(2),
        area_radius_m=500.0,
        site_xy_m=np.array([[0.0, 0.0], [30.0, 0.0]]),
        home_radius_m=240.0,
        capacity_j=30000.0,
        episode_slots=600,
    )


def test_the_rows_of_a_few_uavs_are_exactly_those_of_the_whole_fleet():
    """A runtime encodes only the deciding UAVs of its replica: their tokens are bit for bit the
    whole fleet's encoding, and the other rows are zeros."""
    rng = np.random.default_rng(5)
    for B, U, S in ((1, 64, 50), (3, 7, 30), (1, 2, 5)):
        d = _random_fleet(rng, B, U, S)
        whole = encode_entities(EntityInputs(**d))
        rows = np.sort(rng.choice(U, size=max(1, U // 5), replace=False))
        part = encode_entities(EntityInputs(**d), rows=rows)
        others = np.setdiff1d(np.arange(U), rows)
        for k in whole:
            assert part[k].shape == whole[k].shape and part[k].dtype == whole[k].dtype
            np.testing.assert_array_equal(part[k][:, rows], whole[k][:, rows], err_msg=k)
            assert not part[k][:, others].any(), k
        # lead against the plain definition: the nearest other alive UAV's distance minus mine
        dist = np.linalg.norm(d["sensor_pos_m"][:, None] - d["uav_pos_m"][:, :, None], axis=-1)  # (B,U,S)
        other = np.where(d["uav_alive"][:, None, :, None] & ~np.eye(U, dtype=bool)[None, :, :, None], dist[:, None], np.inf).min(
            axis=2
        )
        lead = np.clip(np.where(np.isfinite(other), other - dist, 1000.0) / 500.0, -2.0, 2.0).astype(np.float32)
        np.testing.assert_array_equal(whole["sensors"][..., SENSOR_FEATURES.index("lead")], lead)
        none = encode_entities(EntityInputs(**d), rows=np.array([], dtype=np.int64))
        assert all(not v.any() for v in none.values())
    with pytest.raises(ValueError, match="rows must index the 2 UAVs"):
        encode_entities(EntityInputs(**d), rows=np.array([2]))


def test_the_tour_rank_alone_is_the_tokens_column():
    """What the tour teacher reads (`encode_tour_rank`) is the `tour_rank` column of the full tokens,
    bit for bit, for the whole fleet and for a few rows (zeros elsewhere, as in the tokens)."""
    rng = np.random.default_rng(9)
    col = SENSOR_FEATURES.index("tour_rank")
    for B, U, S in ((1, 16, 50), (3, 7, 30), (2, 2, 5)):
        d = _random_fleet(rng, B, U, S)
        d["tour_pos"][:, :2] = d["tour_pos"][:, 2:3]  # ties on the tour, and sensors at the reference itself
        keys = ("uav_pos_m", "sensor_pos_m", "tour_pos", "last_sensor", "entry_sensor", "open_mask")
        for rows in (None, np.sort(rng.choice(U, size=max(1, U // 3), replace=False))):
            tokens = encode_entities(EntityInputs(**d), rows=rows)["sensors"][..., col]
            alone = encode_tour_rank(*(d[k] for k in keys), rows=rows)
            assert alone.dtype == tokens.dtype
            np.testing.assert_array_equal(alone, tokens)
        assert (tokens < 1.0).any() and (tokens == 1.0).any()  # open sensors ahead and the rest


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="tour_pos has shape"):
        encode_entities(EntityInputs(**_inputs(tour_pos=np.zeros((1, 3)))))


def test_tour_positions_are_arc_fractions_and_keep_ties_in_order():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 10.0]])
    pos = tour_positions(np.array([0, 1, 2, 3, 4]), pts)
    np.testing.assert_allclose(pos[:4], [0.0, 0.25, 0.5, 0.75], atol=5e-4)  # + 1 cm per step
    assert np.all(pos < 1.0) and np.all(np.diff(pos) > 1e-6)
    assert pos[4] > pos[3]  # coincident with 3 but after it on the tour
    with pytest.raises(ValueError, match="permutation"):
        tour_positions(np.array([0, 0, 1, 2, 3]), pts)
