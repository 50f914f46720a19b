"""Re-spacing the fleet after a loss: the scores against an event simulation, and the fleet in the env."""

import numpy as np
import pytest

from fleet_brain.driver import FleetDriver
from fleet_brain.respace import _scores, respace
from fleet_brain.teacher import TourTeacher
from planning.tours import layout_tours
from tests.conftest import make_scenario
from world_model import BatchedEnv
from world_model.geometry import octagonal_length

V_MPS = 5.0
S = 24
RING_R_M = 200.0


def _ring():
    """S sensors evenly on a circle; the tour is the polygon through them (its sides are the legs)."""
    ang = 2 * np.pi * np.arange(S) / S
    goal = RING_R_M * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    side_m = 2 * RING_R_M * np.sin(np.pi / S)
    return np.arange(S) / S, S * side_m, goal, side_m / V_MPS


def _simulate(entry, wait_s, pos_m, age_s, goal, step_s, laps=3):
    """Every visit of every sensor by survivors that wait, fly straight (octagonal metric) to their
    entry and then around the ring: (peak age at the first visits, peak gap between later visits)."""
    visits = [[] for _ in range(S)]
    start = []
    for e, w, p in zip(entry, wait_s, pos_m, strict=True):
        start.append(w + float(octagonal_length(goal[e] - p)) / V_MPS)
        for k in range(laps * S):
            visits[(e + k) % S].append(start[-1] + k * step_s)
    first = max(age_s[s] + min(visits[s]) for s in range(S))
    lap_s, t0 = S * step_s, max(start) + S * step_s  # a whole lap once every survivor is on the tour
    later = 0.0
    for v in visits:
        lap = np.sort([t for t in v if t0 <= t < t0 + lap_s])
        later = max(later, np.max(np.diff(np.append(lap, lap[0] + lap_s))))
    return first, later


def _after_a_loss():
    """4 UAVs evenly spaced at sensors 0, 6, 12, 18, each just served its sensor; the one at 12 is lost."""
    tour_pos, tour_len, goal, step_s = _ring()
    ahead = np.array([0, 6, 12, 18, 24])
    age = np.array([(ahead[ahead >= s][0] - s) * step_s for s in range(S)])
    place = np.array([0, 6, 18])
    return tour_pos, tour_len, goal, step_s, age, place, goal[place]


def test_waits_even_the_gaps_out_without_raising_the_first_round():
    tour_pos, tour_len, goal, step_s, age, place, pos = _after_a_loss()
    wait = respace(tour_pos, tour_len, goal, pos, place, age, np.ones(S, bool), V_MPS)
    # gaps 6, 12, 6 sensor legs; evened to 8 by waits of 2, 0 and 4 legs (w_ahead = w_behind + gap - 8)
    np.testing.assert_allclose(wait, np.array([2, 0, 4]) * step_s, atol=1e-9)
    keep = _simulate(place, np.zeros(3), pos, age, goal, step_s)
    got = _simulate(place, wait, pos, age, goal, step_s)
    assert keep == pytest.approx((12 * step_s, 12 * step_s))
    assert got == pytest.approx((12 * step_s, 8 * step_s))  # the hole's first round stays; then T / 3


def test_scores_match_the_event_simulation_for_jumps_and_waits():
    tour_pos, tour_len, goal, step_s, age, _place, pos = _after_a_loss()
    rng = np.random.default_rng(3)
    entry = rng.integers(0, S, size=(20, 3))
    wait = rng.uniform(0, 60, size=(20, 3))
    d = octagonal_length(goal[entry] - pos[None]) / V_MPS
    first, steady = _scores(tour_pos * tour_len, age, tour_len, V_MPS, entry, d + wait)
    for c in range(20):
        f, later = _simulate(entry[c], wait[c], pos, age, goal, step_s)
        assert first[c] == pytest.approx(f)
        assert steady[c] == pytest.approx(later)


def test_no_choice_of_entries_beats_twice_the_old_spacing_in_the_first_round():
    """docs/bounds.md "After a loss": n survivors of n + 1 evenly spaced UAVs (spacing g) that fly
    the tour from entries of their choosing, flown to straight, first reach one of the n + 1
    sensors just ahead of the old places (each of age g) no sooner than g after the loss: a first
    round of at least 2 g, whatever the entries. Exhaustively, on the ring (g = 6 legs)."""
    tour_pos, tour_len, goal, step_s, age, place, pos = _after_a_loss()
    entry = np.stack(np.meshgrid(*[np.arange(S)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    d = octagonal_length(goal[entry] - pos[None]) / V_MPS
    first, _ = _scores(tour_pos * tour_len, age, tour_len, V_MPS, entry, d)
    assert first.min() >= 12 * step_s - 1e-9
    assert first[np.all(entry == place, axis=1)][0] == pytest.approx(12 * step_s)  # keeping the places


def test_respace_keeps_a_single_survivor_and_refuses_bad_shapes():
    tour_pos, tour_len, goal, _, age, _, _ = _after_a_loss()
    wait = respace(tour_pos, tour_len, goal, goal[[5]], np.array([5]), age, np.ones(S, bool), V_MPS)
    assert wait.tolist() == [0.0]
    with pytest.raises(ValueError, match="pos_m has shape"):
        respace(tour_pos, tour_len, goal, np.zeros((2, 2)), np.array([0, 6, 18]), age, np.ones(S, bool), V_MPS)
    with pytest.raises(ValueError, match="must be > 0"):
        respace(tour_pos, 0.0, goal, goal[[0, 6]], np.array([0, 6]), age, np.ones(S, bool), V_MPS)


def _fly_loss(sc, keep: bool, monkeypatch):
    if keep:
        monkeypatch.setattr(FleetDriver, "_follow_fleet", lambda self, *a: None)
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    d = FleetDriver(env.model, 1)
    d.reset_tours(layout_tours(d.model, env.world.sensor_pos_m, env.world.uav_pos_m, d.cfg), TourTeacher())
    held = 0
    while not res.done.all():
        w = env.world
        moves = d.step(
            w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, env.model.sensor_operational(w)
        )
        held = max(held, int(d.layer.hold.max()))
        res = env.step(moves)
    monkeypatch.undo()
    return np.array([p[0] for p in env.metrics.slot_peak_s]), d, res, held


def test_the_fleet_re_spaces_after_a_loss_and_flies_the_survivors_tour_time(monkeypatch):
    sc = make_scenario(
        "uav.count=3",
        "uav.start_positions_m=[[2,0],[-2,0],[0,2]]",
        "sensors.count=30",
        "laser.efficiency=0.25",
        "uav.initial_energy_fraction=1.0",
        "time.episode_slots=900",
        "events.uav_lost=[[1,150]]",
    )
    keep, _, res_keep, _ = _fly_loss(sc, True, monkeypatch)
    got, d, res, held = _fly_loss(sc, False, monkeypatch)
    assert d.respaced == 1 and held > 0
    assert res.info["lost"].sum() == 1 and res.info["dead"].sum() == 0 and res_keep.info["dead"].sum() == 0
    tour_s = float(d.tour_len_m[0]) / sc.uav.speed_mps
    late = slice(600, 900)  # a tour after the loss
    # re-spaced, the two survivors pass every sensor half a tour apart; kept places leave the gap
    assert got[late].max() <= 1.05 * tour_s / 2
    assert keep[late].max() >= 1.1 * got[late].max()
    assert got[150:].max() <= keep[150:].max()  # the first round is no worse


def test_a_wait_the_battery_cannot_spare_is_spent_inside_the_charging_area():
    from fleet_brain.targets import TargetLayer
    from world_model import WorldModel

    model = WorldModel.from_scenario(make_scenario("uav.count=2", "uav.start_positions_m=[[1,0],[-1,0]]"))
    L = TargetLayer(model, 1)
    sensors = model.sensor_layout()[None]
    L.target[:] = 0
    L.hold[:] = 5
    L.hold_anywhere[:] = [[False, True]]
    out = np.array([[[400.0, 0.0], [400.0, 10.0]]])  # beyond the 250 m charging radius
    L.moves(out, sensors, np.array([0]))
    assert L.hold[0].tolist() == [5, 4]  # UAV 0 flies on; UAV 1 waits where it is
    assert not np.array_equal(L.flight_goal[0, 0], out[0, 0]) and np.array_equal(L.flight_goal[0, 1], out[0, 1])
    inside = np.array([[[10.0, 0.0], [-10.0, 0.0]]])
    acts = L.moves(inside, sensors, np.array([1]))
    assert L.hold[0].tolist() == [4, 3] and acts[0].tolist() == [4, 4]  # both wait, shuttling
