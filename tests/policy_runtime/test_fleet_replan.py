"""The fleet runtime after a loss: the re-plan in a helper process on both clocks, a helper that
dies, and the state file a restarted process takes the fleet's tour up from."""

import dataclasses
import json
import sys
import time

import numpy as np
import pytest

from fleet_brain.replan_frames import Mission, Request
from planning.mission import SearchPlanner
from planning.replan import TourReplanner
from planning.replan_service import answer
from policy_runtime.fleet_runtime import FleetBrain
from policy_runtime.fleet_runtime import fleet_policy_runtime as runtime_of
from tests.conftest import make_scenario
from tests.policy_runtime.test_fleet_runtime import EXACT, _feed, fleet_policy_runtime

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
