"""The one observation encoder: layout, ordering, masking, normalisation, errors."""

import numpy as np
import pytest

from tests.conftest import make_scenario
from world_model import OBS_LAYOUT_VERSION, ObservationLayout, encode_global_state, encode_observations

# these tests pin column positions of the base layout (M = 5, no optional columns), whatever
# scenarios/paper.toml chooses
BASE = ("observation.stale_sensors=5", "observation.stale_lead=false", "observation.stale_hint=false")


def layout(*extra):
    return ObservationLayout.from_scenario(make_scenario(*BASE, *extra))


def encode(lay, uav_xy, sensor_xy, ages=None, ok=None, energy=15000.0, slot=30, **kw):
    uav = np.asarray(uav_xy, dtype=np.float64)[None]
    sens = np.asarray(sensor_xy, dtype=np.float64)[None]
    U, S = uav.shape[1], sens.shape[1]
    ages = np.zeros((1, S)) if ages is None else np.asarray(ages, dtype=np.float64)[None]
    ok = np.ones((1, S), dtype=bool) if ok is None else np.asarray(ok)[None]
    return encode_observations(
        lay, uav, np.full((1, U), energy), np.ones((1, U), dtype=bool), np.array([slot]), sens, ages, ok, **kw
    )


def test_layout_dimension_and_names():
    lay = layout()
    assert lay.version == OBS_LAYOUT_VERSION == 4
    assert lay.dim == 5 + 4 + 10 * 5 + 5 * 5 + 3 * 4 + 4 == 100
    names = lay.feature_names()
    assert len(names) == lay.dim
    assert names[:9] == [
        "own.x",
        "own.y",
        "own.energy",
        "own.alive",
        "own.time",
        "charge.site_dx",
        "charge.site_dy",
        "charge.boundary_dist",
        "charge.inside",
    ]
    assert names[9:14] == ["sensor0.dx", "sensor0.dy", "sensor0.age", "sensor0.ok", "sensor0.present"]
    assert names[59:64] == ["stale0.dx", "stale0.dy", "stale0.age", "stale0.dist", "stale0.present"]
    assert names[84:88] == ["mate0.dx", "mate0.dy", "mate0.energy", "mate0.alive"]
    assert names[-1] == "agent_id.3"
    assert layout("observation.include_agent_id=false").dim == 96
    assert layout("observation.include_teammates=false", "observation.stale_sensors=0").dim == 63
    assert lay.digest() == layout().digest() != layout("observation.radius_m=150").digest()


def test_own_and_charging_features():
    lay = layout()
    obs = encode(lay, [[300.0, -400.0], [0, 0], [0, 0], [0, 0]], [[0.0, 0.0]], energy=15000.0, slot=150)
    o = obs[0, 0]
    assert o[0:5].tolist() == pytest.approx([0.6, -0.8, 0.5, 1.0, 0.25])
    # nearest LBD site is the origin, 500 m away: vector (-300, 400)/500, (500 - 250)/250, outside
    assert o[5:9].tolist() == pytest.approx([-0.6, 0.8, 1.0, 0.0])
    assert obs[0, 1, 5:9].tolist() == pytest.approx([0.0, 0.0, -1.0, 1.0])
    assert obs[0, :, 96:].tolist() == np.eye(4).tolist()


def test_k_nearest_in_radius_nearest_first_and_masked():
    lay = layout("observation.max_sensors=3", "uav.count=1", "uav.start_positions_m=[[0,0]]")
    sensors = [[150, 0], [0, -20], [300, 0], [10, 0], [0, 199.9]]
    obs = encode(lay, [[0.0, 0.0]], sensors, ages=[60, 120, 30, 300, 0], ok=[True, False, True, True, True])
    block = obs[0, 0, 9:24].reshape(3, 5)
    # in range (200 m): sensors 3 (10 m), 1 (20 m), 0 (150 m), 4 (199.9 m); K = 3 keeps the nearest
    assert block[0].tolist() == pytest.approx([10 / 200, 0, 300 / 600, 1, 1])
    assert block[1].tolist() == pytest.approx([0, -20 / 200, 120 / 600, 0, 1])
    assert block[2].tolist() == pytest.approx([150 / 200, 0, 60 / 600, 1, 1])


def test_fewer_sensors_than_slots_are_zero_padded():
    lay = layout("uav.count=1", "uav.start_positions_m=[[0,0]]")
    obs = encode(lay, [[0.0, 0.0]], [[50, 50], [400, 0]], ages=[6, 6])
    block = obs[0, 0, 9:59].reshape(10, 5)
    assert block[0].tolist() == pytest.approx([0.25, 0.25, 0.01, 1, 1])
    assert np.all(block[1:] == 0)


def test_equal_distances_keep_the_lower_sensor_index_first():
    lay = layout("observation.max_sensors=2", "uav.count=1", "uav.start_positions_m=[[0,0]]")
    obs = encode(lay, [[0.0, 0.0]], [[0, 30], [30, 0], [0, -30], [-30, 0]], ages=[1, 2, 3, 4])
    block = obs[0, 0, 9:19].reshape(2, 5)
    assert block[:, 2].tolist() == pytest.approx([1 / 600, 2 / 600])


def test_known_mask_and_agent_index_for_a_single_runtime():
    lay = layout()
    fleet = [[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [50.0, 50.0]]
    known = np.array([[[False, True]]])
    obs = encode(lay, fleet, [[10, 0], [20, 0]], sensor_known=known, agent_index=np.array([[2]]))
    full = encode(lay, fleet, [[10, 0], [20, 0]])
    assert obs.shape == (1, 1, 100)
    # row 2 of the fleet, as the runtime of UAV 2 sees it: (0, 100) to the sensors
    assert obs[0, 0, 9:11].tolist() == pytest.approx([20 / 200, -100 / 200])  # the unheard nearer one skipped
    assert obs[0, 0, 14:19].tolist() == [0, 0, 0, 0, 0]
    assert obs[0, 0, 96:].tolist() == [0, 0, 1, 0]
    np.testing.assert_array_equal(obs[0, 0, 59:], full[0, 2, 59:])  # stale, mates, id do not use the mask


def test_stale_block_lists_the_oldest_operational_sensors():
    lay = layout("observation.stale_sensors=3", "uav.count=1", "uav.start_positions_m=[[0,0]]")
    sensors = [[100, 0], [0, 300], [-400, 0], [0, -50], [30, 40]]
    obs = encode(lay, [[0.0, 0.0]], sensors, ages=[120, 480, 480, 600, 60], ok=[True, True, True, False, True])
    block = obs[0, 0, 59:74].reshape(3, 5)
    # sensor 3 is the oldest but out of service; 1 and 2 tie at 480 s (lower index first), then 0
    assert block[0].tolist() == pytest.approx([0, 300 / 500, 480 / 600, 300 / 1000, 1])
    assert block[1].tolist() == pytest.approx([-400 / 500, 0, 480 / 600, 400 / 1000, 1])
    assert block[2].tolist() == pytest.approx([100 / 500, 0, 120 / 600, 100 / 1000, 1])


def test_stale_lead_says_how_much_nearer_this_uav_is_than_its_nearest_alive_teammate():
    lay = layout("observation.stale_sensors=2", "observation.stale_lead=true")
    assert lay.dim == 100 - 3 * 5 + 2 and lay.feature_names()[59:71:6] == ["stale0.dx", "stale1.dx"]
    assert lay.feature_names()[64] == "stale0.lead"
    fleet = np.array([[[0.0, 0.0], [300.0, 0.0], [0.0, -100.0], [-50.0, 0.0]]])
    sensors = np.array([[[400.0, 0.0], [0.0, 200.0]]])
    ages = np.array([[500.0, 400.0]])
    alive = np.array([[True, True, True, False]])  # UAV 3 is dead: it claims nothing
    obs = encode_observations(
        lay, fleet, np.full((1, 4), 15000.0), alive, np.array([0]), sensors, ages, np.ones((1, 2), dtype=bool)
    )
    lead = obs[0, :, [64, 70]].T  # (UAV, stale entry)
    d = np.hypot(*(sensors[0][None, :, :] - fleet[0][:, None, :]).transpose(2, 0, 1))  # (U, S) distances
    for u in range(4):
        mates = [v for v in range(3) if v != u]
        want = [(min(d[v, s] for v in mates) - d[u, s]) / 1000.0 for s in range(2)]
        assert lead[u].tolist() == pytest.approx(want, abs=1e-6)
    assert lead[1, 0] == pytest.approx((400 - 100) / 1000)  # UAV 1 is 100 m from sensor 0, UAV 0 400 m
    alone = encode_observations(
        lay,
        fleet,
        np.full((1, 4), 15000.0),
        np.array([[True, False, False, False]]),
        np.array([0]),
        sensors,
        ages,
        np.ones((1, 2), dtype=bool),
    )
    assert alone[0, 0, [64, 70]].tolist() == [1.0, 1.0]  # no alive teammate: the sensor is this UAV's


def test_a_saved_v2_layout_reads_as_v3_without_the_lead_column():
    from world_model.interface import check_interface, policy_interface

    sc = make_scenario(*BASE)
    saved = policy_interface(sc)
    v2 = {**saved, "obs_layout": {k: v for k, v in saved["obs_layout"].items() if k != "stale_lead"} | {"version": 2}}
    check_interface(v2, sc)
    with pytest.raises(ValueError, match="obs_layout.stale_lead: saved False, here True"):
        check_interface(v2, make_scenario(*BASE, "observation.stale_lead=true"))


def test_stale_block_pads_when_few_sensors_are_operational():
    lay = layout("uav.count=1", "uav.start_positions_m=[[0,0]]")
    obs = encode(lay, [[0.0, 0.0]], [[100, 0], [0, 300]], ages=[5, 7], ok=[False, True])
    block = obs[0, 0, 59:84].reshape(5, 5)
    assert block[0, 2] == pytest.approx(7 / 600) and block[0, 4] == 1
    assert np.all(block[1:] == 0)


def test_teammates_block_in_index_order_without_self():
    lay = layout()
    fleet = [[0.0, 0.0], [100.0, 0.0], [0.0, -250.0], [50.0, 50.0]]
    uav = np.asarray(fleet)[None]
    energy = np.array([[30000.0, 15000.0, 3000.0, 0.0]])
    alive = np.array([[True, True, True, False]])
    obs = encode_observations(
        lay, uav, energy, alive, np.array([0]), np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1), dtype=bool)
    )
    mates_of_1 = obs[0, 1, 84:96].reshape(3, 4)
    np.testing.assert_allclose(mates_of_1, [[-0.2, 0, 1.0, 1], [-0.2, -0.5, 0.1, 1], [-0.1, 0.1, 0.0, 0]], atol=1e-6)


def test_bad_shapes_and_indices_are_refused():
    lay = layout()
    with pytest.raises(ValueError, match=r"sensor_ok has shape \(1, 3\), expected \(1, 2\)"):
        encode(lay, [[0.0, 0.0]] * 4, [[10, 0], [20, 0]], ok=[True, True, True])
    fleet = [[0.0, 0.0]] * 4
    with pytest.raises(ValueError, match=r"agent_index must lie in \[0, 4\)"):
        encode(lay, fleet, [[10, 0]], agent_index=np.array([[4]]))
    with pytest.raises(ValueError, match="sensor_known has shape"):
        encode(lay, fleet, [[10, 0]], sensor_known=np.ones((1, 2, 1), dtype=bool))
    with pytest.raises(ValueError, match="fleet has 1 UAVs, the layout expects 4"):
        encode(lay, [[0.0, 0.0]], [[10, 0]])


def test_global_state_blocks():
    lay = layout()
    uav = np.array([[[100.0, 0.0], [0.0, -250.0], [0, 0], [0, 0]]])
    sens = np.array([[[500.0, 0.0], [0.0, 50.0]]])
    st = encode_global_state(
        lay,
        uav,
        np.array([[30000.0, 0.0, 15000.0, 3000.0]]),
        np.array([[True, False, True, True]]),
        np.array([300]),
        sens,
        np.array([[60.0, 0.0]]),
        np.array([[True, False]]),
    )
    assert st.shape == (1, 4 * 4 + 4 * 2 + 1)
    assert st[0, :8].tolist() == pytest.approx([0.2, 0, 0, -0.5, 0, 0, 0, 0])
    assert st[0, 8:12].tolist() == pytest.approx([1.0, 0.0, 0.5, 0.1])
    assert st[0, 12:16].tolist() == [1, 0, 1, 1]
    assert st[0, 16:20].tolist() == pytest.approx([1.0, 0.0, 0.0, 0.1])
    assert st[0, 20:22].tolist() == pytest.approx([0.1, 0.0])
    assert st[0, 22:24].tolist() == [1, 0]
    assert st[0, 24] == pytest.approx(0.5)


def test_hint_points_at_the_best_stale_sensor_this_uav_leads():
    lay = layout("observation.stale_sensors=2", "observation.stale_lead=true", "observation.stale_hint=true")
    assert lay.feature_names()[-6:-4] == ["hint.dx", "hint.dy"] and lay.dim == 100 - 15 + 2 + 2
    sensors = np.array([[[400.0, 0.0], [0.0, 100.0]]])  # A: 400 m east, B: 100 m north of UAV 0
    ages = np.array([[500.0, 400.0]])  # scores for UAV 0: A 500 - 80 = 420, B 400 - 20 = 380
    energy, ok = np.full((1, 4), 15000.0), np.ones((1, 2), dtype=bool)

    def hint(fleet, alive):
        obs = encode_observations(
            lay, np.array([fleet], dtype=float), energy, np.array([alive]), np.array([0]), sensors, ages, ok
        )
        return obs[0, 0, -6:-4].tolist()

    assert hint([[0, 0], [0, -300], [-300, 0], [0, -400]], [True] * 4) == pytest.approx([1.0, 0.0])  # A
    # a teammate is nearer to A: UAV 0 takes B
    assert hint([[0, 0], [350, 0], [-300, 0], [0, -400]], [True] * 4) == pytest.approx([0.0, 1.0])
    # ... unless that teammate is dead
    assert hint([[0, 0], [350, 0], [-300, 0], [0, -400]], [True, False, True, True]) == pytest.approx([1.0, 0.0])


def test_a_saved_v3_layout_without_the_hint_reads_with_the_hint_off():
    from world_model.interface import check_interface, policy_interface

    sc = make_scenario(*BASE)
    saved = policy_interface(sc)
    old = {
        **saved,
        "obs_layout": {k: v for k, v in saved["obs_layout"].items() if k not in ("stale_hint", "hint_speed_mps")}
        | {"version": 3},
    }
    check_interface(old, sc)
    with pytest.raises(ValueError, match="obs_layout.stale_hint: saved False, here True"):
        check_interface(old, make_scenario(*BASE, "observation.stale_hint=true"))


# --- the layout's names are the encoder's columns ----------------------------------------------

# every block on, small: U = 3, K = 2, M = 2 with lead, hint
FULL = (
    "uav.count=3",
    "uav.start_positions_m=[[0,0],[300,-300],[-100,-400]]",
    "observation.max_sensors=2",
    "observation.stale_sensors=2",
    "observation.stale_lead=true",
    "observation.stale_hint=true",
)


def full_inputs():
    """UAV 0 at the origin; s0 in its radio range and the youngest; s1 (500 s) and s2 (400 s) far
    and stalest (UAV 0 is the nearest UAV to both); teammates far from every sensor."""
    return {
        "uav": np.array([[[0.0, 0.0], [300.0, -300.0], [-100.0, -400.0]]]),
        "energy": np.array([[15000.0, 20000.0, 25000.0]]),
        "alive": np.ones((1, 3), dtype=bool),
        "slot": np.array([30]),
        "sensors": np.array([[[100.0, 0.0], [-400.0, 0.0], [0.0, 250.0]]]),
        "ages": np.array([[10.0, 500.0, 400.0]]),
        "ok": np.ones((1, 3), dtype=bool),
    }


def encode_full(lay, x):
    return encode_observations(lay, x["uav"], x["energy"], x["alive"], x["slot"], x["sensors"], x["ages"], x["ok"])


def changed(lay, before, after, row=0):
    """Names of the columns of `row` that differ."""
    names = lay.feature_names()
    return {names[i] for i in np.flatnonzero(before[0, row] != after[0, row])}


def test_layout_blocks_offsets_and_slices_follow_the_feature_names():
    lay = layout(*FULL)
    names = lay.feature_names()
    assert [b.name for b in lay.blocks()] == ["own", "charge", "sensor", "stale", "mate", "hint", "agent_id"]
    assert lay.dim == 5 + 4 + 2 * 5 + 2 * 6 + 2 * 4 + 2 + 3 == len(names) == len(set(names))
    for b in lay.blocks():
        sl = lay.slice(b.name)
        assert names[sl] == b.names() and all(n.startswith(b.name) for n in names[sl])
        cols = lay.columns(b.name)
        assert cols.shape == (b.count, len(b.features))
        assert [names[c] for c in cols.reshape(-1)] == b.names()
    assert [lay.offset(n) for n in names] == list(range(lay.dim))
    assert lay.offset("stale1.lead") == 9 + 10 + 6 + 5 and lay.slice("hint") == slice(39, 41)
    off = layout(*FULL, "observation.stale_hint=false")
    assert off.slice("hint") == slice(39, 39) and off.columns("hint").shape == (0, 2)
    with pytest.raises(ValueError, match="no feature 'hint.dx'"):
        off.offset("hint.dx")
    with pytest.raises(ValueError, match="no block 'radio'"):
        lay.slice("radio")


def test_each_input_moves_exactly_the_columns_named_for_it():
    """One input changed at a time: the columns that change are those whose names say they
    depend on it (a wrong offset in the encoder would move a value under another name)."""
    lay = layout(*FULL)
    x0 = full_inputs()
    base = encode_full(lay, x0)

    def after(**changes):
        x = {k: v.copy() for k, v in x0.items()}
        for key, (index, value) in changes.items():
            x[key][index] = value
        return encode_full(lay, x)

    assert changed(lay, base, after(energy=((0, 0), 3000.0))) == {"own.energy"}
    assert changed(lay, base, after(alive=((0, 0), False))) == {"own.alive"}
    assert changed(lay, base, after(slot=(0, 90))) == {"own.time"}
    # own x: every offset from this UAV along x, its distances and leads, nothing along y
    assert changed(lay, base, after(uav=((0, 0, 0), 1.0))) == {
        "own.x",
        "charge.site_dx",
        "charge.boundary_dist",
        "sensor0.dx",
        "stale0.dx",
        "stale0.dist",
        "stale0.lead",
        "stale1.dx",
        "stale1.dist",
        "stale1.lead",
        "mate0.dx",
        "mate1.dx",
    }
    # a sensor's age: radio entry (s0) or stale entry (s2, still second stalest)
    assert changed(lay, base, after(ages=((0, 0), 20.0))) == {"sensor0.age"}
    assert changed(lay, base, after(ages=((0, 2), 410.0))) == {"stale1.age"}
    assert changed(lay, base, after(ok=((0, 0), False))) == {"sensor0.ok"}
    assert changed(lay, base, after(sensors=((0, 0, 1), 1.0))) == {"sensor0.dy"}
    # a teammate (UAV 2): its energy in each row that sees it, its position in the lead it sets
    moved = after(energy=((0, 2), 6000.0))
    assert [changed(lay, base, moved, row=r) for r in range(3)] == [{"mate1.energy"}, {"mate1.energy"}, {"own.energy"}]
    assert changed(lay, base, after(uav=((0, 2, 1), -399.0))) == {"mate1.dy", "stale0.lead"}
    # the hint alone: its speed flips the choice from s1 (500 - 400/5 > 400 - 250/5) to s2
    slow = ObservationLayout(**{**lay.to_dict(), "hint_speed_mps": 1.0})
    assert changed(lay, base, encode_full(slow, x0)) == {"hint.dx", "hint.dy"}
    assert base[0, 0, lay.slice("hint")].tolist() == [-1.0, 0.0]
    assert encode_full(slow, x0)[0, 0, lay.slice("hint")].tolist() == [0.0, 1.0]
    # the agent id: row r's one at agent_id.r
    assert base[0][:, lay.slice("agent_id")].tolist() == np.eye(3).tolist()
    assert base[0, 1, lay.offset("agent_id.1")] == 1.0


def test_the_encoder_writes_by_name_and_refuses_a_name_nothing_writes(monkeypatch):
    from world_model import observation

    lay = layout(*FULL)
    want = encode_full(lay, full_inputs())
    # a reordered feature tuple moves each value with its name
    monkeypatch.setattr(observation, "SENSOR_FEATURES", observation.SENSOR_FEATURES[::-1])
    monkeypatch.setattr(observation, "STALE_FEATURES", ("present", "age", "dist", "dy", "dx"))
    moved = layout(*FULL)
    assert moved.feature_names() != lay.feature_names()
    got = encode_full(moved, full_inputs())
    for name in lay.feature_names():
        assert got[0, :, moved.offset(name)].tolist() == want[0, :, lay.offset(name)].tolist(), name
    # a feature added to the list without the encoder computing it is refused, not left at 0
    monkeypatch.setattr(observation, "OWN_FEATURES", observation.OWN_FEATURES + ("speed",))
    with pytest.raises(ValueError, match=r"the encoder writes no value for \['own.speed'\]"):
        encode_full(layout(*FULL), full_inputs())


def test_the_agent_id_is_always_the_last_columns(monkeypatch):
    for extra in ((), FULL, ("observation.include_teammates=false",), ("uav.count=1", "uav.start_positions_m=[[0,0]]")):
        lay = layout(*extra)
        assert lay.feature_names()[-lay.n_uav :] == [f"agent_id.{i}" for i in range(lay.n_uav)]
        assert lay.slice("agent_id") == slice(lay.dim - lay.n_uav, lay.dim)
    # a block placed after the agent id is refused when the layout is built
    blocks = ObservationLayout.blocks
    monkeypatch.setattr(ObservationLayout, "blocks", lambda self: blocks(self)[-1:] + blocks(self)[:-1])
    with pytest.raises(ValueError, match="the agent id must be the last 4 columns"):
        layout()


def test_a_saved_v3_layout_reads_as_v4_and_a_different_one_is_refused_naming_the_field():
    from world_model.interface import check_interface, policy_interface
    from world_model.observation import upgrade_layout_dict

    sc = make_scenario(*FULL)
    saved = policy_interface(sc)
    v3 = {**saved, "obs_layout": saved["obs_layout"] | {"version": 3}}  # as the shipped artifacts record it
    assert upgrade_layout_dict(v3["obs_layout"]) == saved["obs_layout"]
    check_interface(v3, sc)
    with pytest.raises(ValueError, match="obs_layout.stale_sensors: saved 2, here 3"):
        check_interface(v3, make_scenario(*FULL, "observation.stale_sensors=3"))
    with pytest.raises(ValueError, match="obs_layout.stale_hint: saved True, here False"):
        check_interface(v3, make_scenario(*FULL, "observation.stale_hint=false"))
    odd = {**v3, "obs_layout": v3["obs_layout"] | {"stale_extra": True}}  # a field v4 does not have
    with pytest.raises(ValueError, match="obs_layout.stale_extra: saved True, here None"):
        check_interface(odd, sc)
    newer = {**saved, "obs_layout": saved["obs_layout"] | {"version": 5}}
    with pytest.raises(ValueError, match="obs_layout.version: saved 5, here 4"):
        check_interface(newer, sc)
    # a v4 layout must have every field: only older versions get the missing ones filled in
    bare = {**saved, "obs_layout": {k: v for k, v in saved["obs_layout"].items() if k != "stale_hint"}}
    with pytest.raises(ValueError, match="obs_layout.stale_hint: saved None, here True"):
        check_interface(bare, sc)
