"""The re-plan helper process's protocol (`planning.replan_service`, `fleet_brain.replan_frames`):
frames, what it answers to bad input, and the same tour as `planning.replan` in the process."""

import io
import pickle
import struct
import subprocess
import sys

import numpy as np
import pytest

from fleet_brain.replan_frames import MAX_FRAME_BYTES, Mission, Reply, Request, read_frame, write_frame
from fleet_brain.teacher import TEACHER_TARGETS
from planning.replan_service import answer, serve
from tests.conftest import make_scenario
from world_model import WorldModel


def _frames(*objs) -> io.BytesIO:
    buf = io.BytesIO()
    for o in objs:
        write_frame(buf, o)
    buf.seek(0)
    return buf


def _replies(out: io.BytesIO) -> list:
    out.seek(0)
    got = []
    while (r := read_frame(out)) is not None:
        got.append(r)
    return got


def test_frames_round_trip_and_bad_frames_are_refused():
    a = {"x": np.arange(3)}
    back = read_frame(_frames(a, "b"))
    np.testing.assert_array_equal(back["x"], a["x"])
    assert read_frame(io.BytesIO()) is None  # the end of the stream
    with pytest.raises(ValueError, match="header cut short"):
        read_frame(io.BytesIO(b"\x01\x02"))
    with pytest.raises(ValueError, match=f"more than {MAX_FRAME_BYTES}"):
        read_frame(io.BytesIO(struct.pack("<Q", MAX_FRAME_BYTES + 1)))
    with pytest.raises(ValueError, match="3 of 10 bytes"):
        read_frame(io.BytesIO(struct.pack("<Q", 10) + b"abc"))


def test_the_service_answers_bad_requests_with_the_reason_and_goes_on():
    sc = make_scenario("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=20")
    model = WorldModel.from_scenario(sc)
    S = model.n_sensor
    good = dict(
        sensor_pos_m=model.sensor_layout(),
        pos_m=model.start_pos_m[:2],
        energy_j=np.full(2, sc.uav.capacity_j),
        age_s=np.full(S, 30.0),
        sensor_ok=np.ones(S, dtype=bool),
    )
    out = io.BytesIO()
    rc = serve(
        _frames(
            Mission(model, TEACHER_TARGETS),
            "not a request",
            Request(4, **(good | {"pos_m": np.zeros((2, 3))}), slots_left=100),
            Request(5, **good, slots_left=0),
        ),
        out,
    )
    r = _replies(out)
    assert rc == 0 and [x.key for x in r] == [-1, 4, 5] and all(x.tour is None for x in r)
    assert "str is no Request" in r[0].error
    assert r[1].error.startswith("ValueError") and "pos_m" in r[1].error
    assert "slots_left = 0" in r[2].error
    # a stream that does not begin with the mission is refused as a whole
    assert serve(_frames(Request(1, **good, slots_left=10)), io.BytesIO()) == 2


# the service as `python -m planning.replan_service` runs it, with a library that prints while it plans
NOISY_SERVICE = """
import sys
from planning import replan_service as s
serve = s.serve
s.serve = lambda inp, out: (print("noise"), serve(inp, out))[1]
sys.exit(s.main())
"""


def test_the_service_process_plans_the_tour_planning_replan_plans(tmp_path):
    """Run as its own process, through its pipes: the reply's tour is the one `replan_tour` gives in
    this process for the same state, and what the search prints never lands among the frames."""
    from planning.replan import TourReplanner

    sc = make_scenario("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=20")
    model = WorldModel.from_scenario(sc)
    S = model.n_sensor
    rng = np.random.default_rng(3)
    state = (
        model.sensor_layout(),
        rng.uniform(-150, 150, (2, 2)),
        np.array([0.6, 0.8]) * sc.uav.capacity_j,
        rng.uniform(0, 120, S),
        np.ones(S, dtype=bool),
        200,
    )
    inp = _frames(Mission(model, TEACHER_TARGETS), Request(9, *state))
    done = subprocess.run(
        [sys.executable, "-c", NOISY_SERVICE],
        input=inp.getvalue(),
        capture_output=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert b"noise" in done.stderr
    (reply,) = _replies(io.BytesIO(done.stdout))
    assert isinstance(reply, Reply) and reply.key == 9 and reply.error == "" and reply.seconds > 0
    want = TourReplanner(TEACHER_TARGETS)(model, *state)
    np.testing.assert_array_equal(reply.tour.tour_pos, want.tour_pos)
    np.testing.assert_array_equal(reply.tour.entries, want.entries)
    assert pickle.dumps(reply.tour.goal_m) == pickle.dumps(want.goal_m)


def test_a_request_ahead_is_planned_from_the_flight_ahead_with_the_ages_uncollected():
    """With `ahead`, the survivors' positions and batteries are those the replica's flight ahead
    reaches (`fly_ahead`), and the ages those of the request plus the slots ahead: nobody is
    taken to have collected on the way (a sensor taken as served that is not would wait a round)."""
    from evaluation.fleet_policy import FleetPolicy
    from fleet_brain.replan_frames import Ahead
    from fleet_brain.teacher import TourTeacher
    from planning.replan import TourReplanner, fly_ahead
    from world_model import BatchedEnv

    sc = make_scenario("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=20")
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy = FleetPolicy(TourTeacher(), cfg=TEACHER_TARGETS)
    policy.reset(env)
    for _ in range(60):
        res = env.step(policy.act(env, res))
    w = env.world
    alive = np.array([True, False, True])  # UAV 1 lost now
    state = (w.sensor_pos_m[0], w.uav_pos_m[0, alive], w.uav_energy_j[0, alive], w.sensor_age_s[0], np.ones(20, bool), 540)

    def ahead():
        return Ahead(policy.driver.replica(TourTeacher()), w.uav_pos_m[0].copy(), w.uav_energy_j[0].copy(), alive, 60, 20)

    model = env.model
    reply = answer(Mission(model, TEACHER_TARGETS), TourReplanner(TEACHER_TARGETS), Request(1, *state, ahead=ahead()))
    pos, energy, flown_age, _, _ = fly_ahead(model, ahead(), state[3], state[4])
    assert (flown_age < state[3] + 20.0).any()  # (the flight ahead collects)
    want = TourReplanner(TEACHER_TARGETS)(model, state[0], pos[alive], energy[alive], state[3] + 20.0, state[4], 520)
    assert reply.error == "" and reply.key == 1
    np.testing.assert_array_equal(reply.tour.tour_pos, want.tour_pos)
    np.testing.assert_array_equal(reply.tour.entries, want.entries)


# a stand-in service: answers every request at once, except key 0, which it never answers
_STALLING_SERVICE = """
import sys, time
from fleet_brain.replan_frames import Reply, read_frame, write_frame
inp, out = sys.stdin.buffer, sys.stdout.buffer
read_frame(inp)  # the mission
while (req := read_frame(inp)) is not None:
    if req.key == 0:
        time.sleep(600)
    write_frame(out, Reply(req.key, None, f"answered {req.key}"))
    out.flush()
"""


def _two_survivors():
    """A 3-UAV, 20-sensor mission and a request's state for two survivors (what a stand-in child answers)."""
    sc = make_scenario("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=20")
    model = WorldModel.from_scenario(sc)
    S = model.n_sensor
    return model, (model.sensor_layout(), np.zeros((2, 2)), np.full(2, 1e4), np.zeros(S), np.ones(S, dtype=bool), 100)


def test_a_request_that_supersedes_a_busy_one_stops_its_child_and_is_answered_by_a_new_one():
    """A second loss while the child still plans for the first: the child is stopped (its reply
    would be dropped anyway) and a new one answers the new request, not after the old one."""
    from policy_runtime.replan_helper import ReplanHelper, wait_for_reply

    model, state = _two_survivors()
    helper = ReplanHelper(model, TEACHER_TARGETS, command=(sys.executable, "-c", _STALLING_SERVICE))
    try:
        helper.request(0, *state)
        first = helper._proc
        assert wait_for_reply(helper, 0, 1.0) == (None, "no reply within 1 s")  # busy for good
        helper.request(1, *state[:1], np.zeros((1, 2)), np.full(1, 1e4), *state[3:])
        assert wait_for_reply(helper, 1, 60.0) == (None, "answered 1")
        assert first.poll() is not None and helper._proc is not first
        assert (helper.started, helper.superseded) == (2, 1) and helper.reply(0) is None  # the old one: never
        # an answered request is no reason to stop the child
        helper.request(2, *state)
        assert wait_for_reply(helper, 2, 60.0) == (None, "answered 2") and (helper.started, helper.superseded) == (2, 1)
    finally:
        helper.close()
    assert first.poll() is not None


_BAD_TOUR_SERVICE = """
import sys
import numpy as np
from fleet_brain.driver import FleetTour
from fleet_brain.replan_frames import Reply, read_frame, write_frame
inp, out = sys.stdin.buffer, sys.stdout.buffer
S = read_frame(inp).model.n_sensor
while (req := read_frame(inp)) is not None:
    n = len(req.pos_m) + (1 if req.key == 0 else 0)  # key 0: an entry too many; key 1: a NaN goal
    goal = np.zeros((S, 2))
    goal[0, 0] = np.nan if req.key == 1 else 0.0
    tour = FleetTour(np.linspace(0, 1, S, endpoint=False), 100.0, goal, np.arange(n))
    write_frame(out, Reply(req.key, tour, "", 123.0))
"""


def test_a_tour_from_the_child_that_a_driver_could_not_fly_is_no_tour_and_says_why():
    from policy_runtime.replan_helper import ReplanHelper, wait_for_reply

    model, state = _two_survivors()
    helper = ReplanHelper(model, TEACHER_TARGETS, command=(sys.executable, "-c", _BAD_TOUR_SERVICE))
    try:
        helper.request(0, *state)
        tour, why = wait_for_reply(helper, 0, 60.0)
        assert tour is None and "unusable" in why and "tour.entries has shape (3,), the mission needs (2,)" in why
        helper.request(1, *state)
        tour, why = wait_for_reply(helper, 1, 60.0)
        assert tour is None and "tour.goal_m holds a value that is not finite" in why
        assert np.isnan(helper.last_peak_s)  # nothing taken from it
    finally:
        helper.close()
