"""Hand-made cases for AoI accounting, the energy ledger, sensors and constraints.

Expected values are computed here from the equations and Table III directly, not from the
package's own helpers.
"""

import itertools
import math

import numpy as np
import pytest

from tests.conftest import make_scenario
from world_model import BatchedEnv

N, NE, E, SE, S, SW, W, NW, HOLD = range(9)
P_ALPHA, P_BETA, V_TIP, V0, D0, RHO, OMEGA, AREA = 14.7517, 41.5409, 80.0, 5.0463, 0.5009, 1.225, 0.1248, 0.1256


def p_flight(v):
    return (
        P_ALPHA * (1 + 3 * v**2 / V_TIP**2)
        + P_BETA * math.sqrt(math.sqrt(1 + v**4 / (4 * V0**4)) - v**2 / (2 * V0**2))
        + 0.5 * D0 * RHO * OMEGA * AREA * v**3
    )


def p_laser(x, y, h=80.0):
    return 1000.0 * 0.15 * math.exp(-1e-6 * math.sqrt(x * x + y * y + h * h))


def one_uav(*extra):
    return make_scenario("uav.count=1", "uav.start_positions_m=[[0,0]]", *extra)


def run(env, actions):
    res = env.reset(0)
    out = [res]
    for a in actions:
        out.append(env.step(np.array([[a] * env.n_uav] if np.isscalar(a) else [a])))
    return out


def test_aoi_one_uav_two_sensors_known_path():
    # Sensor A under the start point, sensor B 200 m east. Collection range is ~61.2 m, so flying
    # east at 5 m/slot collects A in slots 1..12 (x <= 60) and B from slot 28 (x = 140) on.
    T = 45
    sc = one_uav("sensors.count=2", "sensors.positions_m=[[0,0],[200,0]]", f"time.episode_slots={T}")
    env = BatchedEnv(sc, 1)
    assert 60.0 < env.model.comm_range_m < 65.0
    steps = run(env, [E] * T)
    assert steps[-1].info["slot"][0] == T and bool(steps[-1].done[0])
    a_hist = [0.0 if k <= 12 else float(k - 12) for k in range(1, T + 1)]
    b_hist = [float(k) if k < 28 else 0.0 for k in range(1, T + 1)]
    collected = [int(r.info["collected"][0, 0]) for r in steps[1:]]
    assert collected == [1 if k <= 12 else 0 for k in range(1, 28)] + [1] * (T - 27)
    final = steps[-1]
    assert env.world.sensor_age_s[0].tolist() == [a_hist[-1], b_hist[-1]]
    # peak AoI: B reached 28 s when collected; A is 33 s old at the end and never collected again
    assert final.info["peak_aoi_s"][0] == 33.0
    assert final.info["mean_aoi_s"][0] == pytest.approx((sum(a_hist) + sum(b_hist)) / (2 * T))
    # peak so far is non-decreasing and counts the uncollected sensor's growing age
    peaks = [r.info["peak_aoi_s"][0] for r in steps]
    assert peaks[28] == 28.0 and peaks[40] == 28.0 and peaks[41] == 29.0
    assert all(b >= a for a, b in itertools.pairwise(peaks))


def test_never_visited_sensor_counts_at_episode_end():
    sc = one_uav("sensors.count=2", "sensors.positions_m=[[0,0],[400,0]]", "time.episode_slots=30")
    res = run(BatchedEnv(sc, 1), [W, E] * 15)[-1]
    assert res.info["peak_aoi_s"][0] == 30.0


def test_energy_ledger_scripted_flight_through_charging_area():
    # Out east to x = 300 (leaves R_c = 250 m after slot 50), then back west to x = 200.
    sc = one_uav("sensors.count=1", "sensors.positions_m=[[-450,0]]", "time.episode_slots=80")
    env = BatchedEnv(sc, 1)
    actions = [E] * 60 + [W] * 20
    steps = run(env, actions)
    energy, x = 0.6 * 30000.0, 0.0
    for k, a in enumerate(actions, start=1):
        x += 5.0 if a == E else -5.0
        inside = abs(x) <= 250.0
        energy = min(energy - p_flight(5.0) + (p_laser(x, 0.0) if inside else 0.0), 30000.0)
        info = steps[k].info
        assert info["energy_j"][0, 0] == pytest.approx(energy, abs=1e-9)
        assert bool(info["charging"][0, 0]) == inside
        assert info["received_power_w"][0, 0] == pytest.approx(p_laser(x, 0.0) if inside else 0.0, abs=1e-12)
    assert env.world.uav_pos_m[0, 0].tolist() == pytest.approx([200.0, 0.0])
    assert steps[-1].info["energy_used_j"][0, 0] == pytest.approx(80 * p_flight(5.0))
    assert steps[-1].info["energy_received_j"][0, 0] == pytest.approx(
        sum(p_laser(5.0 * k, 0) for k in range(1, 51)) + sum(p_laser(300.0 - 5.0 * k, 0) for k in range(10, 21))
    )


def test_energy_clamps_at_capacity_while_hovering_in_the_beam():
    sc = one_uav(
        "actions.allow_hold=true",
        "uav.initial_energy_fraction=0.99",
        "sensors.count=1",
        "sensors.positions_m=[[-450,0]]",
        "time.episode_slots=10",
    )
    steps = run(BatchedEnv(sc, 1), [HOLD] * 10)
    net = p_laser(0.0, 0.0) - p_flight(0.0)
    expected = [min(29700.0 + net * k, 30000.0) for k in range(1, 11)]
    assert [r.info["energy_j"][0, 0] for r in steps[1:]] == pytest.approx(expected, abs=1e-9)
    assert steps[-1].info["energy_j"][0, 0] == 30000.0
    # at full charge inside R_c the eq. (10) penalty pushes the UAV out: -(R_c - d) * r_pen2
    assert steps[-1].parts.penalty[0, 0] == pytest.approx(-250.0 * 0.002)


def test_reception_energy_per_update():
    sc = one_uav(
        "actions.allow_hold=true",
        "sensors.count=3",
        "sensors.positions_m=[[400,0],[405,0],[400,5]]",
        "uav.start_positions_m=[[400,2]]",
        "time.episode_slots=3",
    )
    steps = run(BatchedEnv(sc, 1), [HOLD] * 3)
    assert steps[1].info["collected"][0, 0] == 3
    assert steps[1].info["energy_delta_j"][0, 0] == pytest.approx(-p_flight(0.0) - 3 * 0.5)


def test_uav_dies_at_zero_energy_and_is_masked():
    sc = one_uav(
        "uav.start_positions_m=[[400,0]]",
        "uav.initial_energy_fraction=0.01",
        "sensors.count=1",
        "sensors.positions_m=[[-450,0]]",
        "time.episode_slots=12",
    )
    steps = run(BatchedEnv(sc, 1), [N] * 12)
    slots_alive = 300.0 / p_flight(5.0)  # 6.2 slots of cruise
    die_at = math.ceil(slots_alive)
    alive = [bool(r.alive[0, 0]) for r in steps[1:]]
    assert alive == [k < die_at for k in range(1, 13)]
    died = [bool(r.info["died"][0, 0]) for r in steps[1:]]
    assert died.index(True) == die_at - 1 and sum(died) == 1
    frozen = steps[die_at].obs[0, 0, :2].tolist()
    assert steps[-1].obs[0, 0, :2].tolist() == frozen
    assert steps[-1].info["energy_j"][0, 0] == 0.0
    assert steps[die_at].parts.penalty[0, 0] < -10.0 + 1e-9  # death penalty in the slot it dies
    assert steps[die_at + 1].reward[0, 0] == 0.0  # nothing after that


def test_geofence_refuses_moves_leaving_the_area():
    sc = one_uav("uav.start_positions_m=[[495,0]]", "sensors.count=1", "sensors.positions_m=[[-450,0]]", "time.episode_slots=3")
    env = BatchedEnv(sc, 1)
    steps = run(env, [E, E, W])
    assert steps[1].info["refused"][0, 0] == False  # noqa: E712  (lands exactly on the boundary)
    assert steps[2].info["refused"][0, 0] == True  # noqa: E712
    assert steps[2].info["energy_delta_j"][0, 0] == pytest.approx(-p_flight(0.0))  # hovered
    assert steps[2].info["geofence_refusals"][0, 0] == 1
    assert env.world.uav_pos_m[0, 0].tolist() == pytest.approx([495.0, 0.0])
    assert steps[2].parts.penalty[0, 0] == pytest.approx(0.005 - 0.1)


def test_hold_is_the_zero_move_after_the_eight_compass_moves():
    from world_model import ACTION_DIRECTIONS, ACTION_NAMES, HOLD_ACTION, N_MOVES, WorldModel

    assert HOLD_ACTION == HOLD == N_MOVES == 8 and ACTION_NAMES[HOLD_ACTION] == "HOLD"
    assert ACTION_DIRECTIONS.shape == (N_MOVES + 1, 2) and not ACTION_DIRECTIONS[HOLD_ACTION].any()
    np.testing.assert_allclose(np.linalg.norm(ACTION_DIRECTIONS[:N_MOVES], axis=1), 1.0)
    assert WorldModel.from_scenario(one_uav()).n_actions == N_MOVES
    assert WorldModel.from_scenario(one_uav("actions.allow_hold=true")).n_actions == N_MOVES + 1
    # on the boundary a hold is no refused move, an outward move is
    sc = one_uav(
        "uav.start_positions_m=[[495,0]]",
        "sensors.count=1",
        "sensors.positions_m=[[-450,0]]",
        "time.episode_slots=3",
        "actions.allow_hold=true",
    )
    env = BatchedEnv(sc, 1)
    steps = run(env, [E, HOLD_ACTION, E])
    assert [bool(s.info["refused"][0, 0]) for s in steps[1:]] == [False, False, True]
    assert env.world.uav_pos_m[0, 0].tolist() == pytest.approx([500.0, 0.0])
    # without actions.allow_hold the hold index is not an action
    env = BatchedEnv(one_uav(), 1)
    env.reset(0)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 8\)"):
        env.step(np.array([[HOLD_ACTION]]))


def test_separation_violation_is_counted_and_penalised():
    sc = make_scenario("uav.count=2", "uav.start_positions_m=[[0,0],[5.5,0]]", "actions.allow_hold=true")
    env = BatchedEnv(sc, 1)
    env.reset(0)
    res = env.step(np.array([[E, HOLD]]))
    assert res.info["collision"][0].tolist() == [True, True]
    assert res.info["collisions"][0].tolist() == [1, 1]
    res = env.step(np.array([[W, HOLD]]))
    assert res.info["collision"][0].tolist() == [False, False]
    assert res.info["collisions"][0].tolist() == [1, 1]


def test_beam_limit_charges_only_as_many_uavs_as_beams():
    sc = make_scenario("uav.count=2", "uav.start_positions_m=[[0,0],[20,0]]", "laser.count=1", "actions.allow_hold=true")
    env = BatchedEnv(sc, 1)
    env.reset(0)
    res = env.step(np.array([[HOLD, HOLD]]))
    assert res.info["charging"][0].tolist() == [True, False]
    sc2 = make_scenario(
        "uav.count=2", "uav.start_positions_m=[[0,0],[20,0]]", "laser.count=1", "laser.beams_per_lbd=2", "actions.allow_hold=true"
    )
    env2 = BatchedEnv(sc2, 1)
    env2.reset(0)
    assert env2.step(np.array([[HOLD, HOLD]])).info["charging"][0].tolist() == [True, True]


def test_faulty_sensor_stops_sending_and_leaves_the_metric():
    sc = one_uav(
        "actions.allow_hold=true",
        "sensors.count=2",
        "sensors.positions_m=[[0,0],[10,0]]",
        "sensors.faulty_ids=[1]",
        "sensors.faulty_from_slot=[3]",
        "time.episode_slots=10",
    )
    steps = run(BatchedEnv(sc, 1), [HOLD] * 10)
    assert [int(r.info["collected"][0, 0]) for r in steps[1:]] == [2, 2, 2] + [1] * 7
    assert [bool(r.info["sensor_ok"][0, 1]) for r in steps] == [True, True, True] + [False] * 8
    assert steps[-1].info["peak_aoi_s"][0] == 1.0  # the faulty sensor's growing age is not counted
    # its status reaches the observation: sensor 1 is the second nearest, 'ok' is feature 3
    obs = steps[-1].obs[0, 0]
    assert obs[9 + 5 + 3] == 0.0 and obs[9 + 5 + 4] == 1.0


def test_sensor_energy_reserve_constraint_c():
    # E_i = 1.3 J, E_theta = 1.0 J: a sensor sends only while E - P_i t_d >= E_theta
    sc = one_uav(
        "actions.allow_hold=true",
        "sensors.count=1",
        "sensors.positions_m=[[0,0]]",
        "sensors.initial_energy_j=1.3",
        "time.episode_slots=8",
    )
    env = BatchedEnv(sc, 1)
    steps = run(env, [HOLD] * 8)
    rate = 1e6 * math.log2(
        1 + 1e8 * 0.1 * (lambda p: p * 10**-0.1 + (1 - p) * 10**-2)(1 / (1 + 9.61 * math.exp(-0.16 * (90.0 - 9.61)))) / 80**2
    )  # sensor right below: h = 0
    tx = 0.1 * 9.6e6 / rate
    energy, sent = 1.3, []
    for _ in range(8):
        ok = energy - 0.1 >= 1.0
        sent.append(int(ok))
        energy -= tx if ok else 0.0
    assert [int(r.info["collected"][0, 0]) for r in steps[1:]] == sent
    assert sum(sent) == 3
    assert env.world.sensor_energy_j[0, 0] == pytest.approx(energy, rel=1e-9)
    assert env.world.sensor_energy_j[0, 0] >= 1.0


def test_grounded_uavs_draw_no_power_collect_nothing_and_take_no_beam():
    from world_model import WorldState, advance_slot

    sc = make_scenario(
        "uav.count=2",
        "uav.start_positions_m=[[0,0],[10,0]]",
        "sensors.count=2",
        "sensors.positions_m=[[0,0],[10,0]]",
        "laser.count=1",
    )
    env = BatchedEnv(sc, 1)
    w = WorldState.initial(env.model, env.layouts_for(0))
    e0 = w.uav_energy_j.copy()
    ev = advance_slot(env.model, w, w.uav_pos_m.copy(), np.zeros((1, 2)), flying=np.array([[False, True]]))
    assert w.uav_energy_j[0, 0] == e0[0, 0]  # on the ground: ledger untouched
    assert w.uav_energy_j[0, 1] == pytest.approx(e0[0, 1] - p_flight(0.0) - 2 * 0.5 + p_laser(10.0, 0.0))
    assert ev.charging_lbd[0].tolist() == [-1, 0]  # the single beam goes to the flyer
    assert ev.collector[0].tolist() == [1, 1]  # both sensors heard by the flyer only
    assert w.uav_alive[0].tolist() == [True, True]
