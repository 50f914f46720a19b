"""The fleet policy's runtime: replica driver, commands, refusal of worlds outside the ranges."""

import dataclasses
import functools
import sys

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from planning.mission import SearchPlanner
from policy_runtime.estimator import EstimatorConfig
from policy_runtime.fleet_artifact import load_fleet_artifact
from policy_runtime.fleet_runtime import fleet_policy_runtime as runtime_of
from policy_runtime.runtime import RuntimeConfig
from sil.autopilot import AutopilotConfig
from sil.closed_loop import ClosedLoopConfig, run_closed_loop
from tests.conftest import make_scenario
from training.export import export_fleet
from training.fleet_train import FleetTrainConfig, FleetTrainer
from training.loading import load_policy

# these runtimes plan their mission's tour at their start, as `lbdsil runtime` without --plan does
fleet_policy_runtime = functools.partial(runtime_of, planner=SearchPlanner())


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet-rt")
    FleetTrainer(make_scenario(), FleetTrainConfig(embed=16, lstm_hidden=16), seed=2).save(d / "f.pt")
    export_fleet(d / "f.pt", d / "f.lbdpolicy")
    return d / "f.lbdpolicy"


EXACT = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0))


def test_closed_loop_without_noise_equals_evaluate(artifact):
    sc = make_scenario("sensors.layout_seed=23", "uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]")
    art = load_fleet_artifact(artifact, sc)
    res = run_closed_loop(art, ClosedLoopConfig(runtime=EXACT, autopilot=AutopilotConfig(failsafe_fraction=0.0)), scenario=sc)
    report = evaluate(load_policy(str(artifact), sc), sc, episodes=1)
    assert res.peak_aoi_s == report["peak_aoi_s"]["mean"]
    assert res.mean_aoi_s == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert all(s["fleet_decisions"] > 0 and s["backend"] == "onnxruntime" for s in res.runtime_status)


def test_closed_loop_equals_evaluate_when_a_uav_is_lost_and_the_fleet_re_spaces(artifact):
    sc = make_scenario(
        "sensors.layout_seed=23",
        "uav.count=3",
        "uav.start_positions_m=[[2,0],[-2,0],[0,2]]",
        "events.uav_lost=[[2,120]]",
        "time.episode_slots=400",
    )
    art = load_fleet_artifact(artifact, sc)
    res = run_closed_loop(art, ClosedLoopConfig(runtime=EXACT, autopilot=AutopilotConfig(failsafe_fraction=0.0)), scenario=sc)
    report = evaluate(load_policy(str(artifact), sc), sc, episodes=1)
    assert report["lost_uavs"] == 1 and res.stats.lost_uavs == 1
    assert res.peak_aoi_s == report["peak_aoi_s"]["mean"]
    assert res.mean_aoi_s == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert all(c is None for c in res.commands[200][2:])  # the lost UAV is given nothing


def test_target_waypoints_send_the_goal_itself(artifact):
    """With waypoints = "target" the command is the target's touch point, the same over the slots
    of one target; with "slot" it is the move rule's 5 m step toward it."""
    from fleet_brain.teacher import TourTeacher

    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    out = {}
    for mode in ("target", "slot"):
        cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints=mode)
        rt = fleet_policy_runtime(art, sc, 0, cfg)
        rt.brain.chooser = TourTeacher()  # a known chooser: the waypoint logic is what is tested
        model = rt.model
        cmds = []
        pos = model.start_pos_m.copy()
        for slot in range(3):
            t = float(slot)
            rt.on_fix(t, pos[0])
            rt.on_battery(t, 20000.0)
            for s, p in enumerate(model.sensor_layout()):
                rt.on_beacon(t, s, p, 5.0 + t, True, radio=False)
            for v in range(1, 4):
                rt.on_teammate(t, v, pos[v], 20000.0, True)
            cmds.append(rt.decide(t, slot))
            pos[0] = (
                cmds[-1].target_m
                if mode == "slot"
                else pos[0] + 5.0 * (cmds[-1].target_m - pos[0]) / np.hypot(*(cmds[-1].target_m - pos[0]))
            )
        out[mode] = (cmds, rt)
    cmds, rt = out["target"]
    tgt = int(rt.brain.driver.layer.target[0, 0])
    assert tgt < rt.model.n_sensor
    goal = rt.brain.driver.layer.goal_m[0, tgt]
    assert all(np.allclose(c.target_m, goal) for c in cmds)
    assert np.hypot(*(goal - rt.model.start_pos_m[0])) > 20.0
    steps = [c.target_m for c in out["slot"][0]]
    assert np.hypot(*(steps[0] - rt.model.start_pos_m[0])) == pytest.approx(5.0)


def test_a_guided_target_is_led_beyond_its_touch_point(artifact):
    """`target_lead_m`: the goal itself while far, then a point the lead beyond it on the line of
    approach, the same point for that goal whatever the noise; sent back to the goal for good once
    half the lead past it; inside the flight area near its edge."""
    sc = make_scenario()
    cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints="target", target_lead_m=10.0)
    rt = fleet_policy_runtime(load_fleet_artifact(artifact, sc), sc, 0, cfg)
    goal = np.array([100.0, 50.0])
    assert np.array_equal(rt.brain._led(goal - [30.0, 0.0], goal), goal)
    assert np.allclose(rt.brain._led(goal - [8.0, 0.0], goal), goal + [10.0, 0.0])
    assert np.allclose(rt.brain._led(goal - [3.0, 1.5], goal), goal + [10.0, 0.0])  # fixed for this goal
    assert np.allclose(rt.brain._led(goal + [4.0, 0.0], goal), goal + [10.0, 0.0])
    assert np.array_equal(rt.brain._led(goal + [6.0, 0.0], goal), goal)  # past: back to it
    assert np.array_equal(rt.brain._led(goal - [2.0, 0.0], goal), goal)  # ... for good
    edge = np.array([sc.area.radius_m - 10.0, 0.0])  # 10 m inside the area
    sent = rt.brain._led(edge - [6.0, 0.0], edge)
    assert np.allclose(sent, edge + [5.0, 0.0])  # half the lead: 5 m inside, past the 4 m margin
    with pytest.raises(ValueError, match="target_lead_m needs waypoints = target"):
        RuntimeConfig(target_lead_m=10.0).validate()
    with pytest.raises(ValueError, match="runtime.guard_wind_mps = -2"):
        RuntimeConfig(guard_wind_mps=-2.0).validate()


def test_a_uav_gives_way_to_a_teammate_of_lower_index_crossing_its_line(artifact):
    """Target waypoints: the teammates of lower index have the right of way. A teammate hovering on
    this UAV's line, or one flying at it (its reported target, or its replica's goal, beyond it): it
    hovers, for at most GIVE_WAY_SLOTS slots in a row; a teammate of higher index, or one hovering
    beside it, changes nothing."""
    from policy_runtime.fleet_runtime import GIVE_WAY_SLOTS

    sc = make_scenario()
    cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints="target")
    rt = fleet_policy_runtime(load_fleet_artifact(artifact, sc), sc, 2, cfg)
    assert rt.brain.protect_m == pytest.approx(sc.uav.min_separation_m + 2.0)
    pos, goal = np.array([0.0, -1.0]), np.array([200.0, -1.0])  # due east
    rt.fleet_alive[0] = True
    rt.fleet_pos[0] = [[300.0, 300.0], [-300.0, 300.0], pos, [-300.0, -300.0]]
    assert rt.brain._give_way(0.0, pos, goal) == (goal, "policy")  # nobody near
    rt.fleet_pos[0, 1] = [2.0, -0.5]  # UAV 1 hovers 2 m ahead, on the line
    for _ in range(GIVE_WAY_SLOTS):
        target, reason = rt.brain._give_way(0.0, pos, goal)
        assert reason == "give way" and np.array_equal(target, pos)
    assert rt.brain._give_way(0.0, pos, goal)[1] == "policy"  # then it flies on
    rt.fleet_pos[0, 1] = [300.0, 300.0]
    rt.fleet_pos[0, 3] = [2.0, -0.5]  # a higher index: its business
    assert rt.brain._give_way(0.0, pos, goal)[1] == "policy"
    rt.fleet_pos[0, 3] = [-300.0, -300.0]
    rt.fleet_pos[0, 0] = [6.0, -1.0]  # UAV 0 heads west, through this one
    rt.on_teammate_target(0.0, 0, [-200.0, -1.0])
    assert rt.brain._give_way(0.0, pos, goal) == (pytest.approx(pos), "give way")  # it hovers
    rt.brain.mate_target.clear()  # the same from its replica's goal
    L = rt.brain.driver.layer
    L.target[0, 0], L.flight_goal = 5, np.tile([-200.0, -1.0], (1, 4, 1))
    assert rt.brain._give_way(0.0, pos, goal)[1] == "give way"
    L.target[0, 0] = -1
    rt.fleet_pos[0, 0] = [1.0, 0.5]  # hovering beside it, no target
    assert rt.brain._give_way(0.0, pos, np.array([-200.0, -1.0]))[1] == "policy"  # flying away from it


def test_runtime_refuses_a_world_outside_the_ranges(artifact):
    sc = make_scenario("laser.efficiency=0.4")
    with pytest.raises(ValueError, match="laser.efficiency = 0.4 is outside"):
        fleet_policy_runtime(load_fleet_artifact(artifact), sc, 0)
    with pytest.raises(ValueError, match="runtime.waypoints"):
        RuntimeConfig(waypoints="wherever").validate()


def test_the_fleet_runtime_imports_no_torch_no_training_no_simulator():
    import subprocess

    code = (
        "import sys, policy_runtime.fleet_runtime, policy_runtime.fleet_artifact; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'training', 'sil')]; "
        "print(','.join(bad)); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_runtime_restarted_mid_mission_takes_up_the_fleets_tour_where_it_is(artifact):
    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    fresh = fleet_policy_runtime(art, sc, 0, EXACT)
    late = fleet_policy_runtime(art, sc, 0, EXACT)
    model = late.model
    pos = np.array([[100.0, 50.0], [-200.0, 10.0], [0.0, 300.0], [50.0, -250.0]])
    for rt, p, slot in ((fresh, model.start_pos_m, 0), (late, pos, 300)):
        t = float(slot)
        rt.on_fix(t, p[0])
        rt.on_battery(t, 20000.0)
        for s, q in enumerate(model.sensor_layout()):
            rt.on_beacon(t, s, q, 10.0, True, radio=False)
        for v in range(1, 4):
            rt.on_teammate(t, v, p[v], 20000.0, True)
        rt.decide(t, slot)
    # the same tour as a runtime that started with the mission, entered at the nearest sensors
    np.testing.assert_array_equal(late.brain.driver.tour_pos, fresh.brain.driver.tour_pos)
    np.testing.assert_array_equal(late.brain.driver.entry_sensor, fresh.brain.driver.entry_sensor)
    near = np.argmin(np.hypot(*(model.sensor_layout()[None] - pos[:, None]).transpose(2, 0, 1)), axis=1)
    np.testing.assert_array_equal(late.brain.driver.layer.last_sensor[0], near)


def _feed(rt, t: float, pos: np.ndarray, silent: tuple[int, ...] = ()) -> None:
    rt.on_fix(t, pos[rt.uav])
    rt.on_battery(t, 20000.0)
    for s, q in enumerate(rt.model.sensor_layout()):
        rt.on_beacon(t, s, q, 10.0 + t, True, radio=False)
    for v in range(rt.model.n_uav):
        if v != rt.uav and v not in silent:
            rt.on_teammate(t, v, pos[v], 20000.0, True)


@pytest.mark.parametrize("first_slot", [3, 34])
def test_a_late_first_decision_still_joins_the_tour_at_the_entries(artifact, first_slot):
    """Lost first samples make a runtime's first decision come a few slots late (3), and from the
    ground the mission begins only once the vehicles reach H (about slot 33): the fleet is still at
    its start positions either way, so the replica joins the tour at the entries as at slot 0, not
    as a mid-mission restart. (After a ground start it once took the latter: all four UAVs took up
    the tour at the same nearest sensor and flew it together.)"""
    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    from fleet_brain.teacher import TourTeacher

    on_time, late = fleet_policy_runtime(art, sc, 1, EXACT), fleet_policy_runtime(art, sc, 1, EXACT)
    for rt, slot in ((on_time, 0), (late, first_slot)):
        rt.brain.chooser = TourTeacher()  # a chooser that ignores the clock: the start logic is tested
        _feed(rt, float(slot), rt.model.start_pos_m)
        rt.decide(float(slot), slot)
    np.testing.assert_array_equal(late.brain.driver.layer.last_sensor, on_time.brain.driver.layer.last_sensor)
    np.testing.assert_array_equal(late.brain.driver.layer.target, on_time.brain.driver.layer.target)
    assert len(set(late.brain.driver.layer.target[0].tolist())) == 4  # four UAVs, four targets


def test_a_runtime_that_begins_after_its_teammates_still_joins_at_its_entry(artifact):
    """From the ground each vehicle begins at H, and a lost startup command delays one runtime by
    a few slots: it begins with its own UAV still at its start and its teammates some way along
    their entry routes. Every UAV keeps its join (the teammates from the route points they have
    reached), exactly as for a runtime that began with them; none takes up the tour at its nearest
    sensor (which sent the late UAV after a teammate, the two flying on as a pair)."""

    from fleet_brain.teacher import TourTeacher

    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    base = fleet_policy_runtime(art, sc, 2, EXACT)
    tour = base.brain.mission_tour()
    start = base.model.start_pos_m
    goal = tour.goal_m[tour.entries]
    # an entry route of one bend each: 60 m off the straight way, half way there
    side = np.stack([-(goal - start)[:, 1], (goal - start)[:, 0]], axis=1)
    bend = 0.5 * (start + goal) + 60.0 * side / np.hypot(*side.T)[:, None]
    tour = dataclasses.replace(tour, entry_via_m=bend[:, None, :])
    first_leg = (bend - start) / np.hypot(*(bend - start).T)[:, None]
    flown = np.array([30.0, 30.0, 0.0, np.hypot(*(bend - start)[3]) + 20.0])  # UAV 2 begins late;
    pos = start + flown[:, None] * first_leg  # UAV 3 is past its bend
    pos[3] = bend[3] + 20.0 * (goal - bend)[3] / np.hypot(*(goal - bend)[3])
    runs = {}
    for name, slot, where in (("with them", 34, start), ("late", 40, pos)):
        rt = fleet_policy_runtime(art, sc, 2, EXACT, tour=tour)
        rt.brain.chooser = TourTeacher()  # a chooser that ignores the clock: the start logic is tested
        _feed(rt, float(slot), where)
        rt.decide(float(slot), slot)
        runs[name] = rt.brain.driver.layer
    L, ref = runs["late"], runs["with them"]
    np.testing.assert_array_equal(L.target, ref.target)
    np.testing.assert_array_equal(L.target[0], tour.entries)  # everyone flies to its entry
    assert (L.last_sensor == -1).all()
    assert L.joining[0].tolist() == [True, True, True, False]  # UAV 3 is on its last leg
    assert L.route_k[0].tolist()[:3] == [0, 0, 0]
    np.testing.assert_allclose(L.flight_goal[0, 2], bend[2])  # this UAV: its own entry route


def test_a_teammate_reported_flying_to_this_uavs_sensor_changes_nothing_here(artifact):
    """Two UAVs heading for one sensor is the teacher's rule (the one behind keeps its place on the
    tour, as in the simulator): a teammate's autopilot reporting this UAV's target as its own makes
    neither runtime give its sensor up."""
    from fleet_brain.teacher import TourTeacher

    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints="target")
    for me, mate in ((1, 0), (0, 1)):
        rt = fleet_policy_runtime(art, sc, me, cfg)
        rt.brain.chooser = TourTeacher()
        pos = rt.model.start_pos_m.copy()
        _feed(rt, 0.0, pos)
        first = rt.decide(0.0, 0)
        mine = int(rt.brain.driver.layer.target[0, me])
        assert mine < rt.model.n_sensor
        # the teammate flies to the same point (the touch point: this UAV's own command may be to
        # give way, the teammates starting 2 m apart)
        rt.on_teammate_target(0.5, mate, rt.brain.driver.layer.goal_m[0, mine])
        _feed(rt, 1.0, pos)
        second = rt.decide(1.0, 1)
        assert int(rt.brain.driver.layer.target[0, me]) == mine and int(rt.brain.driver.layer.target[0, mate]) == mine
        np.testing.assert_array_equal(second.target_m, first.target_m)
        assert rt.counters["teammate_targets_adopted"] == 1


def test_a_sensor_whose_first_beacons_were_lost_is_still_flown_to(artifact):
    """The layout comes with the mission: a UAV whose entry sensor has not been heard from yet
    (lost beacons) still chooses it, as it would with every beacon in."""
    from fleet_brain.teacher import TourTeacher

    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    got = {}
    for lost in (False, True):
        rt = fleet_policy_runtime(art, sc, 1, EXACT)
        rt.brain.chooser = TourTeacher()
        pos = rt.model.start_pos_m
        rt.on_fix(0.0, pos[1])
        rt.on_battery(0.0, 20000.0)
        rt.warm_up()
        entry = None
        for s, q in enumerate(rt.model.sensor_layout()):
            rt.on_beacon(0.0, s, q, 0.0, True, radio=False)
        for v in (0, 2, 3):
            rt.on_teammate(0.0, v, pos[v], 20000.0, True)
        if lost:  # forget what was heard of the sensor it chose
            entry = got[False]
            rt.sensor_seen[entry] = False
        rt.decide(0.0, 0)
        got[lost] = int(rt.brain.driver.layer.target[0, 1])
    assert got[True] == got[False] < sc.sensors.count


def test_uavs_deciding_in_the_same_slot_take_different_sensors():
    """The lower index keeps its pick; the next one takes its best sensor left (by its own
    logits), the charging area when none is; other envs and the charging area never clash."""
    from fleet_brain.teacher import distinct_picks

    S = 3
    inf = -np.inf
    logits = np.array(
        [
            [5.0, 1.0, 0.0, -1.0],  # env 0, UAV a: sensor 0
            [4.0, 3.0, 2.0, 0.0],  # env 0, UAV b: 0 as well -> 1
            [4.0, 3.5, inf, -2.0],  # env 0, UAV c: 0 -> 1 taken -> the charging area (S)
            [9.0, 0.0, 0.0, 0.0],  # env 1: sensor 0 is free there
            [0.0, 0.0, 0.0, 9.0],  # env 0: charging, no clash
            [1.0, 0.0, 0.0, 8.0],
        ],
        dtype=np.float32,
    )  # env 0: charging again
    act = logits.argmax(-1)
    env = np.array([0, 0, 0, 1, 0, 0])
    assert distinct_picks(act, logits, env, S).tolist() == [0, 1, 3, 0, 3, 3]
    assert act.tolist() == [0, 0, 0, 0, 3, 3]  # the input is left as it was


def test_a_teammate_reporting_the_bend_of_a_route_is_taken_to_fly_to_that_routes_sensor(artifact):
    """On a tour leg that bends (a dip into the charging area) a teammate's autopilot reports the
    bend before the touch point. The bend names the sensor (the route of that sensor, flown from
    its tour predecessor): the replica takes it over its own guess and flies that route from the
    bend, so nobody leaves the real target unserved as claimed."""
    from fleet_brain.teacher import TourTeacher

    sc = make_scenario()
    art = load_fleet_artifact(artifact, sc)
    cfg = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0), waypoints="target")
    rt = fleet_policy_runtime(art, sc, 1, cfg)
    rt.brain.chooser = TourTeacher()
    pos = rt.model.start_pos_m.copy()
    _feed(rt, 0.0, pos)
    rt.decide(0.0, 0)
    L = rt.brain.driver.layer
    mate, last, real, guess = 2, 7, 12, 30
    # a bent route into sensor `real` from `last`, two bends (NaN-padded to the layer's K)
    K = max(L.via_m.shape[2], 2)
    via = np.full((1, L.S, K, 2), np.nan)
    via[0, :, : L.via_m.shape[2]] = L.via_m[0]
    via[0, real, :2] = [[40.0, -20.0], [60.0, -35.0]]
    L.via_m = via
    L.route = (
        np.concatenate([L.route, np.full((1, L.U, K - L.route.shape[2], 2), np.nan)], axis=2) if L.route.shape[2] < K else L.route
    )
    L.via_from = L.via_from.copy()
    L.via_from[0, real] = last
    L.last_sensor[0, mate], L.target[0, mate] = last, guess  # the replica guessed another sensor
    # the same bend from another predecessor names nothing: the guess stands
    L.last_sensor[0, mate] = last + 1
    rt.on_teammate_target(0.5, mate, (40.0, -20.0))
    rt.brain._adopt_reported_targets(0.6)
    assert int(L.target[0, mate]) == guess and rt.counters["teammate_targets_adopted"] == 0
    L.last_sensor[0, mate] = last
    rt.on_teammate_target(0.7, mate, (60.0, -35.0))  # its second bend
    rt.brain._adopt_reported_targets(0.8)
    assert int(L.target[0, mate]) == real and rt.counters["teammate_targets_adopted"] == 1
    assert int(L.route_k[0, mate]) == 1 and bool(L.via_active[0, mate])
    np.testing.assert_array_equal(L.route[0, mate, :2], [[40.0, -20.0], [60.0, -35.0]])
    # then its touch point: straight there, no route left
    rt.on_teammate_target(0.9, mate, L.goal_m[0, 5])
    rt.brain._adopt_reported_targets(1.0)
    assert int(L.target[0, mate]) == 5 and not bool(L.via_active[0, mate])
