"""Target-level actions: the move rule, the energy guard's mask and the decision points."""

import numpy as np
import pytest

from fleet_brain.safety import OCT_WORST, EnergyGuard, EnergyGuardConfig, EnergyRule
from fleet_brain.targets import TargetConfig, TargetLayer, steer
from fleet_brain.track import MOVES
from tests.conftest import make_scenario
from world_model import WorldModel


def test_steer_takes_the_compass_move_nearest_in_angle_to_the_goal():
    pos = np.zeros((1, 4, 2))
    goal = np.array([[[100.0, 10.0], [3.0, 100.0], [-50.0, -45.0], [20.0, -60.0]]])
    got = steer(pos, goal, 5.0, np.zeros(2), 500.0)
    for u in range(4):  # independent: the smallest angle between the move and the goal direction
        ang = np.arctan2(goal[0, u, 1], goal[0, u, 0])
        diff = [abs((np.arctan2(m[1], m[0]) - ang + np.pi) % (2 * np.pi) - np.pi) for m in MOVES]
        assert got[0, u] == int(np.argmin(diff))


def test_steer_never_leaves_the_flight_area():
    # on the eastern boundary, a goal straight east: E, NE and SE leave the area; N or S is taken
    got = steer(np.array([[499.0, 0.0]]), np.array([[900.0, 0.0]]), 5.0, np.zeros(2), 500.0)
    q = np.array([499.0, 0.0]) + 5.0 * MOVES[got[0]]
    assert np.hypot(*q) <= 500.0


def _layer(*overrides, num_envs=1, cfg=TargetConfig()):
    sc = make_scenario(
        "sensors.count=3",
        "observation.max_sensors=3",
        "observation.stale_sensors=3",
        "uav.count=2",
        "uav.start_positions_m=[[1.0, 0.0], [-1.0, 0.0]]",
        *overrides,
    )
    model = WorldModel.from_scenario(sc)
    return TargetLayer(model, num_envs, cfg), model


def test_guard_is_one_rule_for_the_planner_and_the_fleet():
    sc = make_scenario()
    model = WorldModel.from_scenario(sc)
    g = EnergyGuard(EnergyGuardConfig(), model)
    pos = np.array([400.0, 0.0])
    # independent: (400 - (250 - 10)) m at worst compass factor, cruise J per metre
    want = (400.0 - 240.0) * OCT_WORST * model.move_power_w / sc.uav.speed_mps
    assert g.home_cost_j(pos) == pytest.approx(want)
    low = want + 2 * g.step_j + g.reserve_j - 1.0  # 1 J short of the way home plus reserve
    assert g.update(np.array(False), pos, np.float64(low))
    assert not g.update(np.array(False), pos, np.float64(low + 2.0))
    rule = EnergyRule(EnergyGuardConfig(), model)
    assert rule.needs_charge(pos, low) and rule.needs_charge(pos, low + 2.0)  # stays until resumed
    assert not rule.needs_charge(np.zeros(2), 0.95 * sc.uav.capacity_j)


def test_the_guard_budgets_the_way_home_for_its_wind():
    from world_model.physics import propulsion_power_w

    sc = make_scenario()
    model = WorldModel.from_scenario(sc)
    calm, windy = EnergyGuard(EnergyGuardConfig(), model), EnergyGuard(EnergyGuardConfig().in_wind(6.0), model)
    pos = np.array([400.0, 0.0])
    # a 6 m/s tailwind at ground speed 5 leaves 1 m/s of airspeed: P(1) per 5 m of ground
    want = (400.0 - 240.0) * OCT_WORST * float(propulsion_power_w(1.0, sc.rotor)) / sc.uav.speed_mps
    assert windy.home_cost_j(pos) == pytest.approx(want) and windy.home_cost_j(pos) > 1.1 * calm.home_cost_j(pos)
    energy = calm.home_cost_j(pos) + 2 * calm.step_j + calm.reserve_j + 100.0
    assert not calm.update(np.array(False), pos, np.float64(energy))
    assert windy.update(np.array(False), pos, np.float64(energy))  # the same charge: home now
    assert EnergyGuardConfig().in_wind(0.0) == EnergyGuardConfig()
    with pytest.raises(ValueError, match="guard.wind_mps = -1"):
        EnergyGuardConfig(wind_mps=-1.0).validate()


def test_allowed_masks_sensors_beyond_the_battery_and_sensors_already_in_reach():
    layer, model = _layer(cfg=TargetConfig(afford="trip"))
    sensors = np.array([[[30.0, 0.0], [200.0, 0.0], [-460.0, 0.0]]])
    pos = np.array([[[0.0, 0.0], [0.0, 100.0]]])
    cap = model.scenario.uav.capacity_j
    g = layer.guard
    # UAV 0 can afford sensor 1 but not the far sensor 2; sensor 0 is within reach (served anyway)
    trip2 = (460.0 - layer.reach_m) * g.j_per_m * 1.082 + g.home_cost_j(sensors[0, 2])
    energy = np.array([[trip2 + 2 * g.step_j + g.reserve_j - 50.0, cap]])
    allowed = layer.allowed(pos, energy, sensors, np.ones((1, 3), dtype=bool))
    assert allowed[0, 0].tolist() == [False, True, False, True]
    assert allowed[0, 1].tolist() == [True, True, True, True]
    # the default ("guard"): any sensor out of reach while the guard has energy to spare
    guard, _ = _layer()
    assert guard.allowed(pos, energy, sensors, np.ones((1, 3), dtype=bool))[0, 0].tolist() == [False, True, True, True]
    spare = g.spare_j(pos[0, 0], energy[0, 0])
    broke = np.array([[energy[0, 0] - spare + 1.0, energy[0, 0] - spare - 1.0]])  # 1 J above / below
    got = guard.allowed(np.array([[[0.0, 0.0], [0.0, 0.0]]]), broke, sensors, np.ones((1, 3), dtype=bool))
    assert got[0, 0].tolist() == [False, True, True, True] and got[0, 1].tolist() == [False, False, False, True]
    with pytest.raises(ValueError, match="targets.afford"):
        TargetConfig(afford="maybe").validate()


def test_a_uav_decides_on_arrival_and_the_guard_sends_a_low_uav_home():
    layer, model = _layer()
    sensors = np.array([[[200.0, 0.0], [0.0, -300.0], [-200.0, 0.0]]])
    ok = np.ones((1, 3), dtype=bool)
    age = np.full((1, 3), 50.0)
    cap = model.scenario.uav.capacity_j
    alive = np.ones((1, 2), dtype=bool)
    pos = np.array([[[0.0, 0.0], [400.0, 300.0]]])
    energy = np.array([[cap, 0.02 * cap]])
    decide, _allowed = layer.decide_mask(pos, energy, alive, sensors, age, ok)
    # UAV 1 is low and outside the charging area: the guard takes it home, it does not decide
    assert decide.tolist() == [[True, False]] and layer.target[0, 1] == layer.charge
    layer.set_targets(decide, np.array([[0, 0]]))
    assert layer.target[0].tolist() == [0, layer.charge]
    pos_now = pos.copy()
    for _ in range(200):
        mv = layer.moves(pos_now, sensors, np.zeros(1, dtype=np.int64))
        pos_now = pos_now + model.step_m * MOVES[mv]
        decide, _ = layer.decide_mask(pos_now, energy, alive, sensors, age, ok)
        if decide[0, 0]:
            break
    # it decided when it entered sensor 0's disc (less the margin), not before
    d = np.hypot(*(pos_now[0, 0] - sensors[0, 0]))
    assert layer.reach_m - model.step_m < d <= layer.reach_m
    assert layer.last_sensor[0, 0] == 0
    with pytest.raises(ValueError, match="targets must lie"):
        layer.set_targets(decide, np.array([[7, 0]]))


def test_target_config_names_bad_fields():
    with pytest.raises(ValueError, match="targets.max_slots"):
        TargetConfig(max_slots=0).validate()
    with pytest.raises(ValueError, match="guard.resume_fraction"):
        TargetConfig(guard=EnergyGuardConfig(resume_fraction=0.01)).validate()


def test_a_via_point_is_flown_through_only_when_coming_from_its_predecessor():
    """Sensor 1 has a via point (after sensor 0): a UAV coming from sensor 0 flies through it and
    then on to sensor 1; a UAV coming from elsewhere flies straight."""
    layer, model = _layer()
    sensors = np.array([[[300.0, 0.0], [0.0, 300.0], [-300.0, 0.0]]])
    via = np.full((1, 3, 2), np.nan)
    via[0, 1] = [20.0, 20.0]
    via_from = np.array([[-1, 0, -1]])
    layer.reset(sensors.copy(), via, via_from)
    layer.last_sensor[0] = [0, 2]
    pos = np.array([[[290.0, 0.0], [-290.0, 0.0]]])
    layer.set_targets(np.ones((1, 2), dtype=bool), np.array([[1, 1]]))
    assert layer.via_active[0].tolist() == [True, False]
    goal = layer.flight_goals(pos, sensors)
    np.testing.assert_allclose(goal[0, 0], [20.0, 20.0])
    np.testing.assert_allclose(goal[0, 1], sensors[0, 1])
    track = [pos[0, 0].copy()]
    for _ in range(200):
        mv = layer.moves(pos, sensors, np.zeros(1, dtype=np.int64))
        pos = pos + model.step_m * MOVES[mv]
        track.append(pos[0, 0].copy())
        if np.hypot(*(pos[0, 0] - sensors[0, 1])) < model.step_m:
            break
    track = np.array(track)
    # UAV 0 passed within two steps of the via point, then reached sensor 1
    assert np.min(np.hypot(*(track - [20.0, 20.0]).T)) <= 2 * model.step_m + 1e-9
    assert np.hypot(*(track[-1] - sensors[0, 1])) < model.step_m and not layer.via_active[0, 0]
    with pytest.raises(ValueError, match="via_m has shape"):
        layer.reset(sensors.copy(), np.zeros((1, 2, 2)))


def test_confirm_served_keeps_a_uav_on_its_sensor_until_the_age_table_shows_the_data_in():
    """... and `cause` says why each UAV decided."""
    from fleet_brain.targets import CONFIRM_SLOTS, DECIDE_CAUSES

    sensors = np.array([[[200.0, 0.0], [0.0, -300.0], [-200.0, 0.0]]])
    ok = np.ones((1, 3), dtype=bool)
    alive = np.ones((1, 2), dtype=bool)
    out = {}
    for confirm in (False, True):
        layer, model = _layer()
        energy = np.full((1, 2), model.scenario.uav.capacity_j)
        far = np.array([[[0.0, 0.0], [0.0, 100.0]]])
        decide, _ = layer.decide_mask(far, energy, alive, sensors, np.full((1, 3), 50.0), ok, confirm_served=confirm)
        layer.set_targets(decide, np.array([[0, 2]]))
        layer.moves(far, sensors, np.zeros(1, dtype=np.int64))
        near = np.array([[[200.0 - layer.reach_m + 1.0, 0.0], [0.0, 100.0]]])  # UAV 0 just inside
        stale = np.full((1, 3), 50.0)  # not served yet
        slots = []
        for _k in range(CONFIRM_SLOTS + 2):
            decide, _ = layer.decide_mask(near, energy, alive, sensors, stale, ok, confirm_served=confirm)
            slots.append(bool(decide[0, 0]))
            if decide[0, 0]:
                break
            layer.moves(near, sensors, np.zeros(1, dtype=np.int64))
        out[confirm] = slots
    assert out[False] == [True]  # the model's rule: in reach is reached
    assert out[True] == [False] * (CONFIRM_SLOTS - 1) + [True]  # waits, then gives up waiting
    # and with the table showing the sensor served since it was chosen, it moves on at once
    layer, model = _layer()
    energy = np.full((1, 2), model.scenario.uav.capacity_j)
    decide, _ = layer.decide_mask(
        np.array([[[0.0, 0.0], [0.0, 100.0]]]), energy, alive, sensors, np.full((1, 3), 50.0), ok, confirm_served=True
    )
    layer.set_targets(decide, np.array([[0, 2]]))
    for _ in range(3):
        layer.moves(np.array([[[0.0, 0.0], [0.0, 100.0]]]), sensors, np.zeros(1, dtype=np.int64))
    fresh = np.array([[1.0, 50.0, 50.0]])  # served one second ago
    decide, _ = layer.decide_mask(
        np.array([[[200.0 - layer.reach_m + 1.0, 0.0], [0.0, 100.0]]]), energy, alive, sensors, fresh, ok, confirm_served=True
    )
    assert decide[0, 0] and layer.last_sensor[0, 0] == 0
    assert [DECIDE_CAUSES[c] for c in layer.cause[0]] == ["reached", ""]  # UAV 1 keeps its target
    # a teammate's visit: the table shows sensor 2 served just now with UAV 1 near it, not in reach
    near_2 = np.array([[[200.0, 0.0], [-200.0 + layer.reach_m + 5.0, 0.0]]])
    decide, _ = layer.decide_mask(near_2, energy, alive, sensors, np.array([[50.0, 50.0, 0.0]]), ok, confirm_served=True)
    assert decide[0, 1] and DECIDE_CAUSES[layer.cause[0, 1]] == "served"


def _fly(layer, model, pos, sensors, energy, slots, ages=None):
    """Fly the layer's moves for `slots` slots; returns positions and the decisions taken."""
    taken = []
    for k in range(slots):
        age = np.full((1, 3), 50.0) if ages is None else ages
        # a sensor within reach this slot is served (age 0), as the env does
        d = np.hypot(*(sensors[0][None] - pos[0][:, None]).transpose(2, 0, 1))
        age = np.where((d <= model.comm_range_m).any(axis=0)[None], 0.0, age)
        decide, _allowed = layer.decide_mask(pos, energy, np.ones((1, 2), dtype=bool), sensors, age, np.ones((1, 3), dtype=bool))
        taken.append(decide.copy())
        if decide.any():
            layer.set_targets(decide, np.where(decide, 2, 0))
        pos = pos + model.step_m * MOVES[layer.moves(pos, sensors, np.array([k]))]
    return pos, np.array(taken)


def test_a_joining_uav_flies_its_entry_route_whole_then_its_entry_sensor_and_only_then_decides():
    """UAV 0 joins through (0, 200) and (150, 200) towards its entry sensor 1 at (300, 200): it
    passes sensor 0 (on its way at (0, 100)) without deciding, goes round both route points, and
    decides first on reaching sensor 1. UAV 1 has no entry route and decides at once."""
    layer, model = _layer()
    sensors = np.array([[[0.0, 100.0], [300.0, 200.0], [-300.0, -300.0]]])
    route = np.full((1, 2, 2, 2), np.nan)
    route[0, 0] = [[0.0, 200.0], [150.0, 200.0]]
    layer.reset(sensors.copy(), entry_via_m=route)
    layer.start_join(np.array([[1, 2]]))
    assert layer.joining[0].tolist() == [True, False] and layer.target[0].tolist() == [1, -1]
    pos = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    energy = np.full((1, 2), model.scenario.uav.capacity_j)
    track = []
    for _ in range(120):
        pos, taken = _fly(layer, model, pos, sensors, energy, 1)
        track.append((pos[0, 0].copy(), bool(taken[0, 0, 0]), bool(layer.joining[0, 0])))
        if taken[0, 0, 0]:
            break
    first = next(i for i, (_, t, _) in enumerate(track) if t)
    near = lambda p, q: np.hypot(*(p - q)) <= 2 * model.step_m + 1e-9  # noqa: E731
    assert any(near(p, [0.0, 200.0]) for p, _, _ in track[:first])
    assert any(near(p, [150.0, 200.0]) for p, _, _ in track[:first])
    assert np.hypot(*(track[first - 1][0] - sensors[0, 1])) <= model.comm_range_m + model.step_m
    assert layer.last_sensor[0, 0] == 1 and not layer.joining[0, 0]


def test_the_guard_ends_a_join():
    layer, model = _layer()
    sensors = np.array([[[0.0, 100.0], [300.0, 200.0], [-300.0, -300.0]]])
    route = np.full((1, 2, 1, 2), np.nan)
    route[0, :, 0] = [[0.0, 200.0], [0.0, -200.0]]
    layer.reset(sensors.copy(), entry_via_m=route)
    layer.start_join(np.array([[1, 2]]))
    pos = np.array([[[1.0, 0.0], [-1.0, 0.0]]])
    energy = np.array([[model.scenario.uav.capacity_j, 0.02 * model.scenario.uav.capacity_j]])
    decide, _ = layer.decide_mask(
        pos, energy, np.ones((1, 2), dtype=bool), sensors, np.full((1, 3), 50.0), np.ones((1, 3), dtype=bool)
    )
    # UAV 1's battery is below the reserve: the guard holds it, its join is over, it decides (in the area)
    assert layer.joining[0].tolist() == [True, False] and layer.charging[0].tolist() == [False, True]
    assert decide[0].tolist() == [False, True]


def test_a_target_a_teammate_serves_from_afar_keeps_the_uav_on_it_and_its_own_visit_counts():
    """The UAV ahead on a shared tour serves what the one behind heads for: the follower keeps its
    target and its place on the tour (no decision, no new last sensor). Shown served with the UAV
    itself in range (a runtime's estimate, a metre short of the disc), it has been there."""
    from fleet_brain.targets import SERVED_NEAR_M

    layer, model = _layer()
    sensors = np.array([[[200.0, 0.0], [0.0, -300.0], [-200.0, 0.0]]])
    ok = np.ones((1, 3), dtype=bool)
    alive = np.ones((1, 2), dtype=bool)
    energy = np.full((1, 2), model.scenario.uav.capacity_j)
    pos = np.array([[[0.0, 0.0], [0.0, 100.0]]])
    decide, _ = layer.decide_mask(pos, energy, alive, sensors, np.full((1, 3), 50.0), ok)
    layer.set_targets(decide, np.array([[0, 1]]))
    served = np.array([[0.0, 0.0, 50.0]])  # sensor 0 and 1 served this slot by someone
    far = model.comm_range_m + SERVED_NEAR_M + 1.0
    near = model.comm_range_m + 0.5 * SERVED_NEAR_M
    pos = np.array([[[200.0 - far, 0.0], [0.0, -300.0 + near]]])
    decide, _ = layer.decide_mask(pos, energy, alive, sensors, served, ok)
    assert decide.tolist() == [[False, True]]
    assert layer.target[0, 0] == 0 and layer.last_sensor[0].tolist() == [-1, 1]


def test_the_guard_sends_a_uav_on_a_route_straight_home():
    """UAV 0 flies to sensor 1 through a via point further out; its battery runs low on the way:
    from that slot it flies at the LBD site, not at the via point (the way home is budgeted straight)."""
    layer, model = _layer()
    sensors = np.array([[[300.0, 0.0], [0.0, 450.0], [-300.0, 0.0]]])
    via = np.full((1, 3, 2), np.nan)
    via[0, 1] = [300.0, 450.0]
    layer.reset(sensors.copy(), via, np.array([[-1, 0, -1]]))
    layer.last_sensor[0] = [0, 2]
    pos = np.array([[[300.0, 60.0], [-290.0, 0.0]]])
    layer.set_targets(np.ones((1, 2), dtype=bool), np.array([[1, 0]]))
    np.testing.assert_allclose(layer.flight_goals(pos, sensors)[0, 0], [300.0, 450.0])
    cap = model.scenario.uav.capacity_j
    low = layer.guard.home_cost_j(pos[0, 0]) + layer.guard.reserve_j + layer.guard.step_j
    layer.decide_mask(
        pos, np.array([[low, cap]]), np.ones((1, 2), dtype=bool), sensors, np.full((1, 3), 50.0), np.ones((1, 3), dtype=bool)
    )
    assert layer.charging[0].tolist() == [True, False] and layer.target[0, 0] == layer.charge
    np.testing.assert_allclose(layer.flight_goals(pos, sensors)[0, 0], layer.guard.site_xy[0])
    assert not layer.via_active[0, 0]
