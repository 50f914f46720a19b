"""A runtime flying heuristic:cycle: the plan it computes is the evaluation's, and so are its moves."""

import functools

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from evaluation.heuristics import make_heuristic
from fleet_brain.cycle_flight import FleetController
from planning.mission import SearchPlanner
from policy_runtime.planner import CycleBrain
from policy_runtime.planner import planner_policy_runtime as runtime_of
from tests.conftest import make_scenario
from tests.policy_runtime.test_runtime import NOISE_FREE, feed_from_env
from world_model import BatchedEnv, WorldModel

# these runtimes plan their mission at their start, as `lbdsil runtime` without --plan does
planner_policy_runtime = functools.partial(runtime_of, planner=SearchPlanner())

SHORT = ("time.episode_slots=240",)


def test_planner_runtimes_fly_exactly_the_evaluated_plan(monkeypatch):
    """Four runtimes, each with its own controller of the plan it computed from the scenario (computed
    once here for the four: the same arguments give the same plan), fly the env's moves slot for
    slot; `evaluate` computes the plan on its own and scores what they flew."""
    import planning.cycle as planner_mod

    real, memo = planner_mod.plan_fleet, {}

    def plan_once(scenario, sensor_pos_m, start_pos_m, cfg, workers=None):
        assert workers is None  # a runtime that plans at its start plans alone: no helper process beside a flight
        key = (scenario, np.asarray(sensor_pos_m).tobytes(), np.asarray(start_pos_m).tobytes(), cfg)
        if key not in memo:
            memo[key] = real(scenario, sensor_pos_m, start_pos_m, cfg)
        return memo[key]

    monkeypatch.setattr(planner_mod, "plan_fleet", plan_once)
    sc = make_scenario(*SHORT)
    rts = [planner_policy_runtime("heuristic:cycle", sc, u, NOISE_FREE) for u in range(sc.uav.count)]
    assert len(memo) == 1
    env = BatchedEnv(sc, 1)
    env.reset(0)
    for slot in range(sc.time.episode_slots):
        feed_from_env(rts, env, float(slot))
        cmds = [rt.decide(float(slot), slot) for rt in rts]
        assert all(c.reason == "planner" and c.kind == "move" for c in cmds), cmds
        env.step(np.array([[c.action for c in cmds]]))
        for u, c in enumerate(cmds):  # the waypoint is where the env moved the UAV
            np.testing.assert_array_equal(c.target_m, env.world.uav_pos_m[0, u])
    report = evaluate(make_heuristic("heuristic:cycle"), sc, episodes=1)
    assert float(env.world.peak_aoi_s[0]) == report["peak_aoi_s"]["mean"]
    assert rts[0].status()["plan_peak_s"] == report["peak_aoi_s"]["mean"]


def test_planner_runtime_restarted_mid_mission_rejoins_its_schedule():
    sc = make_scenario(*SHORT)
    rt = planner_policy_runtime("heuristic:cycle", sc, 1, NOISE_FREE)
    rt.on_fix(120.0, [-150.0, 200.0])
    rt.on_battery(120.0, 15000.0)
    first = rt.decide(120.0, 120)
    target = rt.brain.controller.followers[1].b  # the scheduled point it heads for, on the cycle
    a, b = rt.brain.plan.cycle_m, np.roll(rt.brain.plan.cycle_m, -1, axis=0)
    f = np.clip(np.einsum("ij,ij->i", target - a, b - a) / np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-12), 0, 1)
    assert first.kind == "move" and np.hypot(*(a + f[:, None] * (b - a) - target).T).min() < 1e-6
    assert np.hypot(*(first.target_m - np.array([-150.0, 200.0]))) == pytest.approx(5.0)


def test_a_planner_runtime_without_plan_or_planner_says_what_it_needs():
    """The runtime never plans by itself: without a plan file it must be handed a planner."""
    sc = make_scenario(*SHORT)
    with pytest.raises(ValueError, match=r"heuristic:cycle: no plan for this mission: give a plan file"):
        CycleBrain("heuristic:cycle", sc)
    with pytest.raises(ValueError, match="no plan for this mission"):
        runtime_of("heuristic:cycle", sc, 0, NOISE_FREE)


def test_planner_runtime_refuses_unknown_planners():
    with pytest.raises(ValueError, match="heuristic:cycle"):
        planner_policy_runtime("heuristic:greedy", make_scenario(*SHORT), 0, NOISE_FREE)


def _square_plan(sc, start_pos_m, cfg=None):
    """A plan on a 600 m square cycle, each UAV entering at its own corner: built in milliseconds
    (the start logic and the waypoints are tested, not the planner)."""
    from fleet_brain.cycle_flight import arc_table
    from planning.cycle import entries_plan

    cycle = np.array([[300.0, 300.0], [300.0, -300.0], [-300.0, -300.0], [-300.0, 300.0]])
    table = arc_table(cycle)
    per_uav = np.array([np.argmin(np.hypot(*(table[1] - c).T)) for c in cycle])[: len(start_pos_m)]
    return entries_plan(cycle, start_pos_m, per_uav, table, sc.uav.speed_mps, 3.0, "square")


@pytest.fixture
def square(monkeypatch):
    """planner_policy_runtime with the square plan; the planner settings it asked for are kept in `asked`."""
    asked = []

    def plan(scenario, sensor_pos_m, start_pos_m, cfg, workers=None):
        assert workers is None  # (as above)
        asked.append(cfg)
        return _square_plan(scenario, start_pos_m)

    monkeypatch.setattr("planning.cycle.plan_fleet", plan)  # what SearchPlanner runs
    return asked


def _fly(rt, pos, slots):
    """Decide at these slots from `pos`, moving to each waypoint; the waypoints."""
    out = []
    for slot in slots:
        rt.on_fix(float(slot), pos)
        rt.on_battery(float(slot), 20000.0)
        cmd = rt.decide(float(slot), slot)
        out.append(cmd.target_m.copy())
        pos = cmd.target_m
    return np.array(out)


def test_a_planner_runtime_that_begins_at_its_start_flies_the_plans_join_from_then(square):
    """From the ground the mission begins once the vehicle is at H (about slot 33): a UAV still at
    its start flies the plan's own join, its schedule counted from its first decision, as it would
    have from slot 0 (rejoining the schedule of slot 0 sent it chasing a point half a minute of
    flight ahead: 298 s against 239 s on the paper layout in the model)."""
    sc = make_scenario(*SHORT)
    start = WorldModel.from_scenario(sc).start_pos_m
    on_time, late = (planner_policy_runtime("heuristic:cycle", sc, 1, NOISE_FREE) for _ in range(2))
    np.testing.assert_array_equal(_fly(late, start[1], range(34, 94)), _fly(on_time, start[1], range(60)))
    assert late.brain.begin_slot == 34 and on_time.brain.begin_slot == 0


def test_a_planner_runtime_planned_for_a_ground_start_counts_its_schedule_as_the_env(square, monkeypatch):
    """With uav.takeoff_slots = 20 the env's schedule begins at slot 20: a runtime that begins then
    (or 3 slots late) flies the join of an airborne one from slot 0, and its controller is given the
    env's slot (a charge's rejoin goes where the env's schedule is); one restarted mid-mission rejoins
    at the env's slot itself."""
    sc, ground = make_scenario(*SHORT), make_scenario(*SHORT, "uav.takeoff_slots=20")
    start = WorldModel.from_scenario(sc).start_pos_m
    airborne = _fly(planner_policy_runtime("heuristic:cycle", sc, 1, NOISE_FREE), start[1], range(40))
    seen = []
    real = FleetController.act_one

    def act_one(self, u, pos, energy, slot):
        seen.append(slot)
        return real(self, u, pos, energy, slot)

    monkeypatch.setattr(FleetController, "act_one", act_one)
    for begin in (20, 23):
        seen.clear()
        rt = planner_policy_runtime("heuristic:cycle", ground, 1, NOISE_FREE)
        np.testing.assert_array_equal(_fly(rt, start[1], range(begin, begin + 40)), airborne)
        assert seen == list(range(20, 60)) and rt.brain.begin_slot == begin
    restarted = planner_policy_runtime("heuristic:cycle", ground, 1, NOISE_FREE)
    seen.clear()
    _fly(restarted, np.array([-150.0, 200.0]), [120])
    assert seen == [120] and restarted.brain.begin_slot == 20


def test_a_planner_runtime_with_target_waypoints_sends_its_move_moves_ahead(square):
    """On a free-running clock the autopilot gets the compass move three moves ahead: it flies the
    whole slot at v whatever the estimate's lag or a lost waypoint (with one move it hovered short
    of it and fell behind its schedule for good); the direction is the move's. Near the edge of the
    flight area the waypoint is shortened to stay inside it."""
    import dataclasses

    from policy_runtime.planner import LOOKAHEAD_STEPS

    sc = make_scenario(*SHORT)
    start = WorldModel.from_scenario(sc).start_pos_m
    slot_rt = planner_policy_runtime("heuristic:cycle", sc, 0, NOISE_FREE)
    ahead_rt = planner_policy_runtime("heuristic:cycle", sc, 0, dataclasses.replace(NOISE_FREE, waypoints="target"))
    one, ahead = _fly(slot_rt, start[0], [0])[0], _fly(ahead_rt, start[0], [0])[0]
    assert np.hypot(*(one - start[0])) == pytest.approx(sc.uav.speed_mps)
    np.testing.assert_allclose(ahead - start[0], LOOKAHEAD_STEPS * (one - start[0]))
    R = sc.area.radius_m
    edge = np.array([R - 7.0, 0.0])
    np.testing.assert_allclose(ahead_rt.brain._ahead(edge, edge + [5.0, 0.0]), edge + [5.0, 0.0])  # one move: 2 m inside
    np.testing.assert_allclose(ahead_rt.brain._ahead(edge - [5.0, 0.0], edge), edge + [5.0, 0.0])  # two fit


def test_a_planner_runtime_on_noisy_fixes_plans_with_discs_shrunk_by_the_noise(square):
    """Flying on an estimate strays from the planned chords by its error too, and a disc passed at
    its edge is missed for a lap: the plan's tracking margins grow by two fix sigmas. Without noise
    the plan is the evaluated one; settings given explicitly are flown as given."""
    import dataclasses

    from fleet_brain.cycle_flight import CycleConfig
    from policy_runtime.estimator import EstimatorConfig

    sc = make_scenario(*SHORT)
    noisy = dataclasses.replace(NOISE_FREE, estimator=EstimatorConfig(fix_sigma_m=2.0))
    planner_policy_runtime("heuristic:cycle", sc, 0, NOISE_FREE)
    planner_policy_runtime("heuristic:cycle", sc, 0, noisy)
    planner_policy_runtime("heuristic:cycle", sc, 0, noisy, CycleConfig(margins_m=(3.0, 4.0)))
    assert [c.margins_m for c in square] == [(3.0,), (7.0,), (3.0, 4.0)]
    assert square[0] == CycleConfig()


def test_a_planner_runtime_budgets_the_wind_it_is_given(square):
    """`guard_wind_mps`: the plan and the runtime's energy rule both budget the way home for it."""
    import dataclasses

    sc = make_scenario(*SHORT)
    rt = planner_policy_runtime("heuristic:cycle", sc, 0, dataclasses.replace(NOISE_FREE, guard_wind_mps=6.0))
    assert square[-1].guard.wind_mps == 6.0 and rt.brain.plan_cfg.guard.wind_mps == 6.0
    assert (
        rt.brain.controller.rules[0].guard.j_per_m
        > planner_policy_runtime("heuristic:cycle", sc, 0, NOISE_FREE).brain.controller.rules[0].guard.j_per_m
    )
