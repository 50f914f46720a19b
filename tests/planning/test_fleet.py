"""The target-level fleet driver and its tour teacher in the batched env."""

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from evaluation.fleet_policy import teacher_policy
from evaluation.heuristics import make_heuristic
from fleet_brain.driver import FleetDriver, FleetTour
from fleet_brain.ranges import WorldRanges
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from planning.tours import layout_tours
from tests.conftest import make_scenario
from world_model import BatchedEnv, WorldModel


class _Recorder(TourTeacher):
    """The teacher, checking every choice against what the guard allows."""

    def reset(self, driver):
        super().reset(driver)
        self.bad = 0
        self.first = {}

    def choose(self, driver, tokens, allowed, decide):
        pick = super().choose(driver, tokens, allowed, decide)
        chosen = np.take_along_axis(allowed, pick[..., None], -1)[..., 0]
        self.bad += int((decide & ~chosen).sum())
        for b, u in zip(*np.nonzero(decide), strict=True):
            self.first.setdefault((b, u), int(pick[b, u]))
        return pick


def _fly(sc, chooser, num_envs=1, seed=0):
    env = BatchedEnv(sc, num_envs)
    res = env.reset(seed)
    d = FleetDriver(env.model, num_envs)
    d.reset_tours(layout_tours(d.model, env.world.sensor_pos_m, env.world.uav_pos_m, d.cfg), chooser)
    while not res.done.all():
        w = env.world
        ok = env.model.sensor_operational(w)
        res = env.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    return env, d, res


class _OnWholeTokens(_Recorder):
    """The teacher handed the whole tokens (as the imitation's student chooser hands them to it)."""

    reads = "tokens"


def test_the_teacher_decides_the_same_on_its_rank_column_alone_as_on_the_whole_tokens():
    """The driver hands the tour teacher its one column (`reads = "tour_rank"`): the flight, every
    choice and every figure are those of the teacher reading the whole tokens."""
    sc = make_scenario("uav.count=3", "sensors.count=30", "time.episode_slots=300", "events.uav_lost=[[1, 120]]")
    flights = [_fly(sc, chooser, num_envs=2) for chooser in (_Recorder(), _OnWholeTokens())]
    (env_a, _, res_a), (env_b, _, res_b) = flights
    assert flights[0][1].chooser.first == flights[1][1].chooser.first and len(flights[0][1].chooser.first) == 6
    np.testing.assert_array_equal(env_a.world.uav_pos_m, env_b.world.uav_pos_m)
    np.testing.assert_array_equal(res_a.info["peak_aoi_s"], res_b.info["peak_aoi_s"])
    np.testing.assert_array_equal(env_a.world.sensor_age_s, env_b.world.sensor_age_s)


def test_teacher_follows_the_shared_tour_from_its_entries_and_beats_the_wedge_tours():
    sc = make_scenario()
    rec = _Recorder()
    _env, d, res = _fly(sc, rec)
    assert rec.bad == 0  # never a target the guard forbids
    # every UAV's first target is its entry sensor or, if that is already in reach, one after it
    for u in range(sc.uav.count):
        entry, first = d.entry_sensor[0, u], rec.first[(0, u)]
        ahead = (d.tour_pos[0, first] - d.tour_pos[0, entry]) % 1.0
        assert ahead < 0.1
    assert len(set(d.entry_sensor[0].tolist())) == sc.uav.count
    assert res.info["dead"].sum() == 0 and res.info["collisions"].sum() == 0
    tour = evaluate(make_heuristic("heuristic:tour"), sc, episodes=1)["peak_aoi_s"]["mean"]
    assert res.info["peak_aoi_s"][0] < tour


@pytest.mark.parametrize(
    "overrides, served",
    [
        (
            (
                "laser.efficiency=0.1",
                "uav.count=6",
                "sensors.count=80",
                "sensors.layout_seed=7",
                "uav.start_positions_m=[[2,0],[-2,0],[0,2],[0,-2],[2,2],[-2,-2]]",
            ),
            True,
        ),
        # 20 % battery far out at eta 0.10: recharging to the resume level takes most of the episode
        (
            (
                "laser.efficiency=0.1",
                "uav.count=3",
                "sensors.count=40",
                "uav.initial_energy_fraction=0.2",
                "uav.start_positions_m=[[300,300],[-350,0],[0,-380]]",
            ),
            False,
        ),
    ],
)
def test_the_guard_keeps_every_uav_alive_at_low_laser_efficiency(overrides, served):
    sc = make_scenario(*overrides)
    _env, _d, res = _fly(sc, TourTeacher())
    assert res.info["dead"].sum() == 0
    assert res.info["min_energy_j"].min() > 0.03 * sc.uav.capacity_j  # the reserve held
    if served:  # no sensor kept its age from slot 0
        assert res.info["peak_aoi_s"][0] < sc.time.episode_slots * sc.time.slot_s


def test_teacher_policy_runs_in_evaluate_like_any_controller():
    sc = make_scenario("sensors.layout_seed=101")
    a = evaluate(teacher_policy(TargetConfig(tour="best")), sc, episodes=2)
    b = evaluate(make_heuristic("heuristic:tour-targets"), sc, episodes=1)  # the shipped tour
    assert a["peak_aoi_s"]["per_episode"][0] == a["peak_aoi_s"]["per_episode"][1] == b["peak_aoi_s"]["mean"]


def test_ranges_refuse_worlds_outside_them_naming_the_field():
    r = WorldRanges()
    r.check(make_scenario())
    with pytest.raises(ValueError, match=r"uav.count = 9 is outside what the policy was trained for \(2..8\)"):
        r.check(make_scenario("uav.count=9", "uav.start_positions_m=" + str([[2 * i, 0] for i in range(9)])))
    with pytest.raises(ValueError, match="laser.efficiency = 0.05"):
        r.check(make_scenario("laser.efficiency=0.05"))
    with pytest.raises(ValueError, match="ranges.uavs"):
        WorldRanges(uavs=(5, 2)).validate()
    with pytest.raises(ValueError, match="unknown keys"):
        WorldRanges.from_dict({"uavs": [2, 8], "colour": "red"})


def test_driver_and_tour_search_refuse_mismatched_shapes():
    sc = make_scenario()
    model = WorldModel.from_scenario(sc)
    with pytest.raises(ValueError, match="sensor_pos_m has shape"):
        layout_tours(model, np.zeros((1, 49, 2)), np.zeros((1, 4, 2)), TargetConfig())
    with pytest.raises(ValueError, match="start_pos_m has shape"):
        layout_tours(model, np.zeros((1, 50, 2)), np.zeros((2, 4, 2)), TargetConfig())
    d = FleetDriver(model, 2)
    tour = layout_tours(model, model.sensor_layout()[None], model.start_pos_m[None], TargetConfig(tour="tspn"))[0]
    with pytest.raises(ValueError, match="1 tours for 2 env copies"):
        d.reset_tours([tour], TourTeacher())
    with pytest.raises(ValueError, match="tour 1 is of 49 sensors and 4 UAVs"):
        short = FleetTour(tour.tour_pos[:49], tour.length_m, tour.goal_m[:49], tour.entries)
        d.reset_tours([tour, short], TourTeacher())


def test_the_cycle_planners_tour_serves_every_sensor_and_comes_from_its_plan():
    sc = make_scenario("sensors.layout_seed=101")
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    d = FleetDriver(env.model, 1, TargetConfig(tour="cycle"))
    d.reset_tours(layout_tours(d.model, env.world.sensor_pos_m, env.world.uav_pos_m, d.cfg), TourTeacher())
    # every goal lies in its sensor's collection disc, tour positions are distinct, entries distinct
    reach = env.model.comm_range_m
    assert np.all(np.hypot(*(d.layer.goal_m[0] - env.world.sensor_pos_m[0]).T) <= reach)
    assert len(np.unique(d.tour_pos[0])) == sc.sensors.count
    assert len(set(d.entry_sensor[0].tolist())) == sc.uav.count
    while not res.done.all():
        w = env.world
        ok = env.model.sensor_operational(w)
        res = env.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
    assert res.info["dead"].sum() == 0 and res.info["peak_aoi_s"][0] < 600
    with pytest.raises(ValueError, match="targets.tour"):
        TargetConfig(tour="scenic").validate()


def test_the_best_tour_is_the_candidate_the_teacher_flies_best():
    """tour = "best" picks among the cycle plan's tour and the TSPN tour (both ways, several
    entries); flown on their own, neither "cycle" nor "tspn" beats it, and it is reproducible."""
    from planning.tours import fleet_tour

    sc = make_scenario(
        "sensors.layout_seed=7", "sensors.count=30", "uav.count=3", "uav.start_positions_m=[[2,0],[-1,1.7],[-1,-1.7]]"
    )

    def fly(tour: str) -> tuple[int, float]:
        env = BatchedEnv(sc, 1)
        res = env.reset(0)
        d = FleetDriver(env.model, 1, TargetConfig(tour=tour))
        d.reset_tours(layout_tours(d.model, env.world.sensor_pos_m, env.world.uav_pos_m, d.cfg), TourTeacher())
        while not res.done.all():
            w = env.world
            ok = env.model.sensor_operational(w)
            res = env.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
        return int(res.info["dead"].sum()), float(res.info["peak_aoi_s"][0])

    best, cycle, tspn = fly("best"), fly("cycle"), fly("tspn")
    assert best[0] == 0 and best <= cycle and best <= tspn
    model = WorldModel.from_scenario(sc)
    cfg = TargetConfig(tour="best")
    t = fleet_tour(model, model.sensor_layout(), model.start_pos_m, cfg)
    import planning.tours

    planning.tours._TOUR_CACHE.clear()  # planned afresh (a runtime in another process)
    again = fleet_tour(model, model.sensor_layout(), model.start_pos_m, cfg)
    np.testing.assert_array_equal(t.tour_pos, again.tour_pos)
    np.testing.assert_array_equal(t.entries, again.entries)
    assert t.source
    with pytest.raises(ValueError, match="targets.tour_entries"):
        TargetConfig(tour_entries=0).validate()


def test_teacher_takes_the_next_open_sensor_whoever_heads_there_and_charges_when_it_cannot_afford_it():
    """Env 0: UAV 1 takes sensor 1, the next open one on its tour, though UAV 0 (not deciding) heads
    there (it keeps its place behind a teammate instead of leapfrogging it). Env 1: both decide in
    this slot with sensor 1 next: UAV 0 takes it, UAV 1 its next one (sensor 0), or they would fly
    on as a pair. Env 2: UAV 0 has no open sensor (charging area, index S) and UAV 1's next one
    (sensor 0) is beyond its battery (the guard forbids it): it charges first."""
    from types import SimpleNamespace

    from world_model.entities import SENSOR_FEATURES

    S = 3
    sensors = np.zeros((3, 2, S, len(SENSOR_FEATURES)), dtype=np.float32)
    rank = SENSOR_FEATURES.index("tour_rank")
    sensors[:2, :, :, rank] = [0.1, 0.0, 0.2]
    sensors[2, 0, :, rank] = 1.0
    sensors[2, 1, :, rank] = [0.0, 0.1, 1.0]
    allowed = np.ones((3, 2, S + 1), dtype=bool)
    allowed[2, 1, :S] = False
    decide = np.array([[False, True], [True, True], [True, True]])
    driver = SimpleNamespace(B=3, U=2, S=S)
    pick = TourTeacher().choose(driver, {"sensors": sensors}, allowed, decide)
    assert pick[0, 1] == 1 and pick[1].tolist() == [1, 0] and pick[2].tolist() == [S, S]


def test_on_the_cycle_plans_tour_the_teacher_joins_and_flies_as_the_plan():
    """The tour of `heuristic:cycle`'s plan carries each UAV's plan entry point and the plan's bends:
    every UAV flies its entry route whole (no decision before its entry sensor, whatever it serves
    on the way), passes its entry point, and the fleet keeps the plan's spacing, so the teacher is
    no worse than the plan it follows (the planner's own simulated peak)."""
    from planning.cycle import best_candidate
    from planning.tours import _plan_tours

    sc = make_scenario("sensors.layout_seed=202")
    model = WorldModel.from_scenario(sc)
    layout, start = np.asarray(model.sensor_layout(), float), np.asarray(model.start_pos_m, float)
    plan = best_candidate(sc, layout, start)
    tour = _plan_tours(model, layout, start, TargetConfig(tour="cycle"))[0]
    np.testing.assert_array_equal(tour.entry_via_m[:, 0], plan.entries_m)
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    d = FleetDriver(env.model, 1, TargetConfig(tour="cycle"))
    d.reset_tours([tour], TourTeacher())
    assert d.layer.joining[0].all() and (d.layer.target[0] == tour.entries).all()
    closest = np.full(sc.uav.count, np.inf)
    first_decision = np.full(sc.uav.count, -1)
    while not res.done.all():
        w = env.world
        closest = np.minimum(closest, np.hypot(*(w.uav_pos_m[0] - plan.entries_m).T))
        ok = env.model.sensor_operational(w)
        res = env.step(d.step(w.uav_pos_m, w.uav_energy_j, w.uav_alive, w.slot, w.sensor_pos_m, w.sensor_age_s, ok))
        for u in np.flatnonzero(d.last_decide[0] & (first_decision < 0)):
            first_decision[u] = int(w.slot[0])
            # the first decision comes on reaching the entry sensor
            assert d.layer.last_sensor[0, u] == tour.entries[u]
    assert (closest <= 2 * model.step_m + 1e-9).all()
    assert res.info["dead"].sum() == 0
    assert res.info["peak_aoi_s"][0] <= plan.simulated_peak_s


def test_entry_progress_finds_who_is_on_its_way_onto_the_tour_and_how_far():
    """A UAV at its start, or on its way start -> entry route -> entry sensor, is joining (and has
    passed the route points behind it); one elsewhere, or farther along than it can have flown
    since the mission began, is not."""
    from fleet_brain.driver import FleetTour, entry_progress

    goal = np.array([[200.0, 0.0], [0.0, 200.0], [-150.0, 0.0]])
    via = np.full((3, 2, 2), np.nan)
    via[0] = [[100.0, 100.0], [200.0, 100.0]]  # UAV 0: two bends, then down to sensor 0
    via[1, 0] = [0.0, 100.0]  # UAV 1: one, on the straight way to sensor 1
    tour = FleetTour(np.array([0.0, 0.3, 0.6]), 1000.0, goal, np.array([0, 1, 2]), entry_via_m=via)
    start = np.zeros((3, 2))
    at_start, next_via = entry_progress(tour, start, start + 1.0, tol_m=15.0, max_arc_m=0.0)
    assert at_start.all() and next_via.tolist() == [0, 0, 0]
    pos = np.array(
        [
            [150.0, 102.0],  # on UAV 0's second leg, 2 m off it
            [3.0, 150.0],  # past UAV 1's bend, on its last leg
            [-40.0, 40.0],
        ]
    )  # 40 m off UAV 2's way: taking up the tour elsewhere
    on_way, next_via = entry_progress(tour, start, pos, tol_m=15.0, max_arc_m=400.0)
    assert on_way.tolist() == [True, True, False]
    assert next_via[:2].tolist() == [1, 1]  # UAV 0 heads for its second bend; UAV 1 has none left
    # 60 m flown since the mission began at most: neither can be that far along its way
    assert entry_progress(tour, start, pos, tol_m=15.0, max_arc_m=60.0)[0].tolist() == [False, False, False]
