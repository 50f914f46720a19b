"""The fleet policy's runtime: replica driver, commands, refusal of worlds outside the ranges."""

import dataclasses
import functools
import json
import sys
import time

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from fleet_brain.replan_frames import Mission, Request
from planning.mission import SearchPlanner
from planning.replan import TourReplanner
from planning.replan_service import answer
from policy_runtime.estimator import EstimatorConfig
from policy_runtime.fleet_artifact import load_fleet_artifact
from policy_runtime.fleet_runtime import FleetBrain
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
    import sys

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
    import dataclasses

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


SMALL = ("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=30")


def _lose_teammate(rt, pos, first_slot: int = 3) -> int:
    """Teammate 2 reports for `first_slot` slots, then falls silent until it is lost; the slot of the
    loss (its first decision without teammate 2)."""
    for slot in range(first_slot):
        _feed(rt, float(slot), pos)
        assert rt.decide(float(slot), slot).kind != "wait"
    slot = first_slot
    while True:
        _feed(rt, float(slot), pos, silent=(2,))
        cmd = rt.decide(float(slot), slot)
        if not rt.fleet_alive[0, 2]:
            return slot, cmd
        assert slot - (first_slot - 1.0) <= rt.cfg.teammate_lost_s
        slot += 1


def _until(done, rt, feed, timeout_s: float = 240.0):
    """Call `feed()` (one slot's inputs and decision) until `done()`, for `timeout_s` of wall time at most."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, f"no re-plan within {timeout_s} s: {rt.status()}"
        feed()
        time.sleep(0.05)


def test_a_teammate_silent_too_long_is_lost_and_the_survivors_re_plan_in_a_helper_while_they_fly():
    """Free-running: at the loss the survivors re-space at once, and a helper process re-plans for
    the slot the tour is expected at (`replan_lead_s` ahead: the replica flown on in the model).
    The tour is the service's answer to that request, and it is taken at that slot, not before,
    even when it comes sooner. A teammate heard again re-spaces the fleet on it."""
    sc = make_scenario(*SMALL)
    rt = fleet_policy_runtime(None, sc, 0, dataclasses.replace(EXACT, replan_lead_s=12.0))
    try:
        pos = rt.model.start_pos_m.copy()
        d, helper = rt.brain.driver, rt.brain.helper
        asked = []
        real_request = helper.request
        helper.request = lambda key, *a, ahead: (asked.append((a, ahead)), real_request(key, *a, ahead=ahead))[1]
        loss, cmd = _lose_teammate(rt, pos)
        assert cmd.kind == "move" and rt.counters["teammates_lost"] == 1
        assert (d.replanned, d.respaced) == (0, 1) and rt.replanning and len(asked) == 1
        (state, ahead), tour_before = asked[0], d.tour_pos.copy()
        assert (ahead.slot, ahead.slots) == (loss, 12) and list(ahead.alive) == [True, True, False]
        assert ahead.driver is not d and ahead.driver.replanner is None
        deadline = time.monotonic() + 240.0
        while not helper.seconds:  # the reply is in before the slot it is for
            assert time.monotonic() < deadline, rt.status()
            time.sleep(0.05)
        for slot in range(loss + 1, loss + 12):
            _feed(rt, float(slot), pos, silent=(2,))
            assert rt.decide(float(slot), slot).kind == "move"
            assert d.replanned == 0 and rt.replanning
        _feed(rt, float(loss + 12), pos, silent=(2,))
        rt.decide(float(loss + 12), loss + 12)
        assert (d.replanned, d.respaced) == (1, 1) and rt.brain.replan_failed == "" and not rt.replanning
        want = answer(Mission(rt.model, rt.brain.targets), TourReplanner(rt.brain.targets), Request(0, *state, ahead=ahead))
        np.testing.assert_array_equal(d.tour_pos[0], want.tour.tour_pos)
        np.testing.assert_array_equal(d.entry_sensor[0, [0, 1]], want.tour.entries)
        assert not np.array_equal(d.tour_pos, tour_before)  # a tour for 2, not the one planned for 3
        assert helper.started == 1 and rt.brain.status()["replan_s"]
        slot = loss + 13
        _feed(rt, float(slot), pos)  # heard again: back in the fleet, re-spaced on the new tour
        rt.decide(float(slot), slot)
        assert rt.fleet_alive[0].all() and (d.replanned, d.respaced) == (1, 2)
    finally:
        rt.close()
    assert helper._proc is None


def test_in_lockstep_the_slot_of_the_loss_waits_for_the_re_plan_and_takes_it_as_the_evaluation_does():
    """Lockstep: the decision of the loss's slot is "wait" (no command, no decision counted, the
    status says re-planning) until the helper's tour has come; that slot then takes it, with no
    re-spacing, as the evaluation's driver does in the same slot."""
    sc = make_scenario(*SMALL)
    rt = fleet_policy_runtime(None, sc, 0, EXACT)
    rt.clock_speed = 0.0  # lockstep
    try:
        pos = rt.model.start_pos_m.copy()
        d = rt.brain.driver
        loss, cmd = _lose_teammate(rt, pos)
        decisions = rt.counters["decisions"]
        assert cmd.kind == "wait" and cmd.target_m is None and rt.replanning and d.respaced == 0
        waits = [cmd]

        def again():
            waits.append(rt.decide(float(loss), loss))

        _until(lambda: waits[-1].kind != "wait", rt, again)
        assert waits[-1].kind == "move" and rt.counters["decisions"] == decisions + 1
        assert (d.replanned, d.respaced) == (1, 0) and not rt.replanning and rt.brain.replan_holds == 1
        replanned = d.tour_pos.copy()
        # a reconnect mid-mission takes up the re-planned tour its teammates fly, not the mission's
        rt.reset_memory()
        _feed(rt, float(loss + 1), pos, silent=(2,))
        rt.decide(float(loss + 1), loss + 1)
        np.testing.assert_array_equal(rt.brain.driver.tour_pos, replanned)
        assert rt.brain.driver.replanned == 0 and rt.brain.helper.started == 1  # (no second re-plan)
        # a new mission, from its start: the mission's tour again
        rt.reset_memory()
        _feed(rt, 0.0, pos)
        rt.decide(0.0, 0)
        assert not np.array_equal(rt.brain.driver.tour_pos, replanned) and rt.brain._replanned is None
    finally:
        rt.close()


def test_a_re_plan_helper_that_dies_or_is_missing_leaves_the_survivors_re_spaced(tmp_path):
    """A helper that cannot start or exits answers with no tour and why: lockstep stops waiting and
    the slot re-spaces; the runtime goes on."""
    sc = make_scenario(*SMALL)
    rt = fleet_policy_runtime(None, sc, 0, EXACT)
    rt.clock_speed = 0.0  # lockstep
    rt.brain.helper.command = (sys.executable, "-c", "import sys; sys.stdin.buffer.read(8); sys.exit(3)")
    try:
        pos = rt.model.start_pos_m.copy()
        d = rt.brain.driver
        loss, cmd = _lose_teammate(rt, pos)
        cmds = [cmd]
        _until(lambda: cmds[-1].kind != "wait", rt, lambda: cmds.append(rt.decide(float(loss), loss)), 30.0)
        assert (d.replanned, d.respaced) == (0, 1)
        assert "exited" in rt.brain.replan_failed and "code 3" in rt.brain.replan_failed
    finally:
        rt.close()


def test_a_fleet_runtime_without_plan_or_planner_says_what_it_needs():
    """The runtime never plans its tour by itself: without a plan file it must be handed a planner."""
    sc = make_scenario()
    with pytest.raises(ValueError, match=r"heuristic:tour-targets: no plan for this mission: give a plan file"):
        FleetBrain(None, sc)
    with pytest.raises(ValueError, match="no plan for this mission"):
        runtime_of(None, sc, 0, EXACT)
    with pytest.raises(ValueError, match="state file '/nowhere/s.json': its directory does not exist"):
        FleetBrain(None, sc, planner=SearchPlanner(), state_file="/nowhere/s.json")


def test_a_re_plan_that_would_come_after_the_end_is_not_asked_for():
    """On a fast clock (x100: the 30 s a re-plan is expected to take are 3000 slots) the survivors
    re-space and no helper is started."""
    rt = fleet_policy_runtime(None, make_scenario(*SMALL), 0, EXACT)
    rt.clock_speed = 100.0
    try:
        _, cmd = _lose_teammate(rt, rt.model.start_pos_m.copy())
        d = rt.brain.driver
        assert cmd.kind == "move" and (d.replanned, d.respaced) == (0, 1) and not rt.replanning
        assert rt.brain.helper.started == 0 and "after the episode's end" in rt.brain.replan_failed
    finally:
        rt.close()


def test_a_runtime_process_restarted_after_a_re_plan_flies_the_re_planned_tour_from_its_state_file(tmp_path):
    """The state file keeps the tour the fleet took after a loss: a new process of the runtime (its
    supervisor restarted it) takes it up, and decides what the runtime that went on decides, with
    no re-plan of its own. A new mission (a slot before the loss) and the episode's end remove the
    file; another mission's file is not taken; a broken one is reported and the plan's tour flown."""
    from policy_runtime import tour_memory

    sc = make_scenario(*SMALL)
    state = tmp_path / "uav1.state.json"
    rt = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
    rt.clock_speed = 0.0  # lockstep: the loss's slot takes the tour
    restarted = []
    try:
        pos = rt.model.start_pos_m.copy()
        loss, cmd = _lose_teammate(rt, pos)
        cmds = [cmd]
        _until(lambda: cmds[-1].kind != "wait", rt, lambda: cmds.append(rt.decide(float(loss), loss)))
        assert rt.brain.driver.replanned == 1 and state.is_file() and not rt.brain.resumed
        mission = tour_memory.mission_digest(sc, rt.brain.mission_tour())
        mem = tour_memory.load(state, mission, rt.model.n_sensor, rt.model.n_uav)
        rec = mem.replanned
        assert mem.pending_slot == -1  # (written when the loss was asked about, cleared by the tour)
        assert rec.slot == loss and list(rec.alive) == [True, True, False]
        np.testing.assert_array_equal(rec.tour.tour_pos, rt.brain.driver.tour_pos[0])
        np.testing.assert_array_equal(rec.tour.entries, rt.brain.driver.entry_sensor[0])
        np.testing.assert_array_equal(rec.pos_m, pos)
        assert tour_memory.load(state, "0" * 16, rt.model.n_sensor, rt.model.n_uav) is None  # another mission's

        new = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
        restarted.append(new)
        new.clock_speed = 0.0
        for r in (rt, new):
            _feed(r, float(loss + 1), pos, silent=(2,))
        went_on, came_back = rt.decide(float(loss + 1), loss + 1), new.decide(float(loss + 1), loss + 1)
        assert new.brain.resumed and new.brain.status()["resumed_tour"] and new.brain.tour_digest() == rt.brain.tour_digest()
        assert (came_back.kind, came_back.action) == (went_on.kind, went_on.action)
        np.testing.assert_array_equal(came_back.target_m, went_on.target_m)
        assert new.brain.helper.started == 0 and new.brain.driver.replanned == 0  # no re-plan of its own
        # without the file, a restarted process flies the plan's tour among teammates on another
        plain = fleet_policy_runtime(None, sc, 0, EXACT)
        restarted.append(plain)
        _feed(plain, float(loss + 1), pos, silent=(2,))
        plain.decide(float(loss + 1), loss + 1)
        assert plain.brain.tour_digest() != rt.brain.tour_digest()

        # a broken file: said, counted, and the plan's tour flown
        state.write_text(json.dumps({"format": 2, "kind": "fleet_replan", "mission": mission, "replanned": {"slot": "x"}}))
        broken = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
        restarted.append(broken)
        _feed(broken, float(loss + 1), pos, silent=(2,))
        broken.decide(float(loss + 1), loss + 1)
        assert "replanned.pos_m" in broken.brain.state_file_error and broken.counters["state_file_errors"] == 1
        assert not broken.brain.resumed and broken.brain.tour_digest() == plain.brain.tour_digest()

        # a new mission removes it; so does the end of the episode
        tour_memory.save(state, mission, mem)
        fresh = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
        restarted.append(fresh)
        _feed(fresh, 0.0, pos)
        fresh.decide(0.0, 0)
        assert not state.exists() and not fresh.brain.resumed
        tour_memory.save(state, mission, mem)
        rt.end_mission()
        assert not state.exists() and rt.brain._replanned is None
    finally:
        for r in (rt, *restarted):
            r.close()


def test_a_state_file_with_bad_content_is_refused_by_name(tmp_path):
    from policy_runtime import tour_memory

    path = tmp_path / "s.json"
    assert tour_memory.load(path, "m", 5, 2) is None  # none yet
    rec = {"slot": 4, "alive": [True, False], "pos_m": [[0, 0], [1, 1]]}
    tour = {"source": "", "length_m": 10.0, "tour_pos": [0.0, 0.2, 0.4, 0.6, 0.8], "goal_m": [[0, 0]] * 5, "entries": [0, 2]}
    tour.update(via_m=None, via_from=None, entry_via_m=None)

    def doc(replanned=None, pending=None, **top):
        return {"format": 2, "kind": "fleet_replan", "mission": "m", "replanned": replanned, "pending": pending, **top}

    cases = [
        ("not json", "not a state file"),
        (doc(kind="fleet_tour"), "not a state file of format 2"),
        (doc({**rec, "slot": -1, "tour": tour}), "replanned.slot = -1"),
        (doc({**rec, "alive": [True], "tour": tour}), "replanned.alive must be 2 booleans"),
        (doc({**rec, "pos_m": [[0, "x"], [1, 1]], "tour": tour}), "replanned.pos_m is not numeric"),
        (doc({**rec, "pos_m": [[0, float("nan")], [1, 1]], "tour": tour}), "finite"),
        (doc({**rec, "tour": {**tour, "entries": [0, 9]}}), "tour.entries must be sensor indices"),
        (doc(rec), "tour.tour_pos is missing"),
        (doc([1]), "replanned must be an object or null"),
        (doc(None, {"slot": 3, "lost": [0, 1]}), "pending.lost must be 2 booleans"),
        (doc(None, {"slot": None, "lost": [False, True]}), "pending.slot = None"),
    ]
    for d, why in cases:
        path.write_text(d if isinstance(d, str) else json.dumps(d))
        with pytest.raises(ValueError, match=why):
            tour_memory.load(path, "m", 5, 2)
    path.write_text(json.dumps(doc({**rec, "tour": tour}, {"slot": 9, "lost": [False, True]})))
    mem = tour_memory.load(path, "m", 5, 2)
    got = mem.replanned
    assert got.slot == 4 and list(got.alive) == [True, False] and list(got.tour.entries) == [0, 2]
    assert mem.pending_slot == 9 and list(mem.pending_lost) == [False, True]
    tour_memory.save(path, "m", mem)  # and back
    again = tour_memory.load(path, "m", 5, 2)
    assert again.pending_slot == 9 and np.array_equal(again.replanned.tour.tour_pos, got.tour.tour_pos)
    path.write_bytes(b" " * (tour_memory.MAX_BYTES + 1))
    with pytest.raises(ValueError, match="more than a state file's"):
        tour_memory.load(path, "m", 5, 2)


def test_a_mutated_state_file_is_taken_or_refused_by_name_never_raising_anything_else(tmp_path):
    """Seeded mutations of a whole record (values swapped for others of any JSON type, bytes cut or
    flipped, arrays nested deep): `load` gives a record, None, or a ValueError naming the file."""
    from policy_runtime import tour_memory

    path = tmp_path / "s.json"
    tour = {"source": "", "length_m": 10.0, "tour_pos": [0.0, 0.2, 0.4, 0.6, 0.8], "goal_m": [[0, 0]] * 5, "entries": [0, 2]}
    tour.update(via_m=[None, [[1.0, 2.0]], None, None, None], via_from=[-1, 0, -1, -1, -1], entry_via_m=None)
    good = {"format": 2, "kind": "fleet_replan", "mission": "m", "pending": {"slot": 9, "lost": [False, True]}}
    good["replanned"] = {"slot": 4, "alive": [True, False], "pos_m": [[0, 0], [1, 1]], "tour": tour}
    rng = np.random.default_rng(20261225)
    values = [None, True, -1, 0, 2**70, 1e308, "x", [], {}, [[1, 2]], [None], [[[1]]], "NaN", -0.5, [1, 2, 3, 4, 5]]

    def mutate(node):
        if isinstance(node, dict) and node and rng.random() < 0.7:
            k = list(node)[rng.integers(len(node))]
            node[k] = mutate(node[k])
        elif isinstance(node, list) and node and rng.random() < 0.7:
            i = int(rng.integers(len(node)))
            node[i] = mutate(node[i])
        else:
            return values[rng.integers(len(values))]
        return node

    outcomes = {"record": 0, "none": 0, "refused": 0}
    for case in range(1500):
        text = json.dumps(mutate(json.loads(json.dumps(good))))
        if case % 5 == 0:  # bytes cut or flipped
            data = bytearray(text.encode())
            data[rng.integers(len(data))] ^= 1 << int(rng.integers(8))
            text = data[: rng.integers(1, len(data) + 1)].decode(errors="replace")
        if case % 97 == 0:
            text = "[" * 50000
        path.write_text(text)
        try:
            got = tour_memory.load(path, "m", 5, 2)
        except ValueError as exc:
            assert str(path) in str(exc)
            outcomes["refused"] += 1
        else:
            outcomes["none" if got is None else "record"] += 1
    assert all(outcomes.values()), outcomes  # each outcome came up


def test_a_runtime_restarted_while_its_fleet_re_plans_sees_the_loss_again_and_plans_the_same_tour(tmp_path):
    """Lockstep: a runtime that dies while its slot waits for the re-plan has written the loss down
    (`pending`); its next process, at the same slot, counts the teammate as lost again (not as
    never heard of), asks its own child from the same picture, and takes the same tour."""
    from policy_runtime import tour_memory

    sc = make_scenario(*SMALL)
    state = tmp_path / "uav1.state.json"
    first = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
    first.clock_speed = 0.0
    runtimes = [first]
    try:
        pos = first.model.start_pos_m.copy()
        loss, cmd = _lose_teammate(first, pos)
        assert cmd.kind == "wait"
        mem = tour_memory.load(state, tour_memory.mission_digest(sc, first.brain.mission_tour()), 30, 3)
        assert mem.replanned is None and mem.pending_slot == loss and list(mem.pending_lost) == [False, False, True]
        first.close()  # the process dies, its child with it
        again = fleet_policy_runtime(None, sc, 0, EXACT, state_file=str(state))
        again.clock_speed = 0.0
        runtimes.append(again)
        _feed(again, float(loss), pos, silent=(2,))
        cmds = [again.decide(float(loss), loss)]
        assert cmds[0].kind == "wait" and again.replanning  # the loss, seen again
        _until(lambda: cmds[-1].kind != "wait", again, lambda: cmds.append(again.decide(float(loss), loss)))
        # the tour an unbroken runtime takes from the same picture
        whole = fleet_policy_runtime(None, sc, 0, EXACT)
        whole.clock_speed = 0.0
        runtimes.append(whole)
        wloss, wcmd = _lose_teammate(whole, pos)
        wcmds = [wcmd]
        _until(lambda: wcmds[-1].kind != "wait", whole, lambda: wcmds.append(whole.decide(float(wloss), wloss)))
        assert wloss == loss and again.brain.tour_digest() == whole.brain.tour_digest()
        assert again.brain.driver.replanned == 1 and (cmds[-1].kind, cmds[-1].action) == (wcmds[-1].kind, wcmds[-1].action)
        assert tour_memory.load(state, tour_memory.mission_digest(sc, again.brain.mission_tour()), 30, 3).pending_slot == -1
    finally:
        for r in runtimes:
            r.close()
