"""The bound from a state mid-episode (`planning.state_bound`): worked out by hand, never beaten by
an exhaustive search over every joint compass action from that state, tight on one sensor."""

import math

import numpy as np
import pytest

from planning.octagon import oct_disc_dist
from planning.state_bound import state_lower_bound, state_lower_bound_subset
from tests.planning.test_bound import reachable, tiny
from world_model import WorldModel, WorldState


def _state(sc, ages_s, alive=None) -> tuple[WorldModel, WorldState]:
    model = WorldModel.from_scenario(sc)
    st = WorldState.initial(model, model.sensor_layout()[None])
    st.sensor_age_s[:] = ages_s
    if alive is not None:
        st.uav_alive[0] = alive
    return model, st


def test_one_sensor_worked_out_by_hand():
    sc = tiny([(0, 0)], [(40, 0)], 20)
    model, st = _state(sc, [30.0])
    r = model.comm_range_m + 1e-6
    k = math.ceil(oct_disc_dist(40.0, 0.0, r) / model.step_m)  # 40 m east, minus the range, in 5 m moves
    assert k == math.ceil((40.0 - r) / 5.0) == 7
    assert state_lower_bound(model, st) == (30.0 + k, 0)
    short = tiny([(0, 0)], [(40, 0)], 3)  # the episode ends first: the age at its last slot
    assert state_lower_bound(*_state(short, [30.0])) == (33.0, 0)


def test_only_survivors_count():
    sc = tiny([(35, 0), (-40, 0)], [(40, 0), (-5, 0)], 20)
    model, st = _state(sc, [10.0, 2.0])
    assert state_lower_bound(model, st) == (11.0, 0)  # in range of UAV 0 after one move
    model, st = _state(sc, [10.0, 2.0], alive=[False, True])
    r = model.comm_range_m + 1e-6
    k = math.ceil(oct_disc_dist(80.0, 0.0, r) / model.step_m)
    assert state_lower_bound(model, st) == (10.0 + k, 0)


CASES = {
    # (UAVs, sensors, their ages (s), slots left)
    "two-sides": ([(0, 0)], [(20, 0), (-20, 0)], [5.0, 8.0], 12),
    "old-and-far": ([(0, 0)], [(30, 10), (-10, 5), (5, -25)], [12.0, 0.0, 6.0], 14),
    "pair": ([(10, 0), (-10, 0)], [(30, 5), (-25, 10), (0, -22)], [9.0, 3.0, 14.0], 8),
}


@pytest.mark.parametrize("subset", [2, 10])  # 2: fewer than the sensors, so the subsets differ
@pytest.mark.parametrize("name", sorted(CASES))
def test_no_flight_from_the_state_beats_either_bound(name, subset):
    uavs, sensors, ages, slots = CASES[name]
    sc = tiny(uavs, sensors, slots)
    one_s, _ = state_lower_bound(*_state(sc, ages))
    subset_s, chosen = state_lower_bound_subset(*_state(sc, ages), subset=subset)
    assert len(chosen) <= subset
    assert subset_s >= one_s > max(ages)  # each says more than the ages already there
    assert not reachable(sc, round(subset_s) - 1, ages_s=np.array(ages))


def test_one_survivor_for_two_sensors_on_opposite_sides():
    # 20 m either side: 3 moves to the first disc, then 5 across (40 m less both ranges): the older
    # first at slot 3 (8 + 3), the other at slot 8 (5 + 8 = 13): what the best flight does
    sc = tiny([(0, 0)], [(20, 0), (-20, 0)], 14)
    model, st = _state(sc, [5.0, 8.0])
    assert state_lower_bound(model, st)[0] == 11.0
    bound_s, subset = state_lower_bound_subset(model, st)
    assert bound_s == 13.0 and sorted(subset) == [0, 1]
    assert reachable(sc, 13, ages_s=np.array([5.0, 8.0])) and not reachable(sc, 12, ages_s=np.array([5.0, 8.0]))
    two = tiny([(0, 3), (0, -3)], [(20, 0), (-20, 0)], 14)  # a second survivor takes the other side
    assert state_lower_bound_subset(*_state(two, [5.0, 8.0]))[0] == 11.0


def test_tight_on_one_sensor():
    sc = tiny([(0, 0)], [(30, 20)], 12)
    bound_s, _ = state_lower_bound(*_state(sc, [4.0]))
    b = round(bound_s)
    assert reachable(sc, b, ages_s=np.array([4.0])) and not reachable(sc, b - 1, ages_s=np.array([4.0]))


def test_an_ended_episode_is_refused():
    sc = tiny([(0, 0)], [(30, 0)], 5)
    model, st = _state(sc, [0.0])
    st.slot[:] = 5
    with pytest.raises(ValueError, match="no slot left"):
        state_lower_bound(model, st)
