"""The plan file: the mission's tour round-trips exactly; a plan for another mission is refused."""

import dataclasses
import json

import numpy as np
import pytest

from fleet_brain.driver import FleetDriver, FleetTour
from fleet_brain.plan_file import load_plan, tour_from_dict, tour_to_dict, write_plan
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from planning.tours import layout_tours, mission_tour
from tests.conftest import make_scenario
from world_model import WorldModel

TSPN = TargetConfig(tour="tspn")  # milliseconds to plan


def _same(a: FleetTour, b: FleetTour) -> None:
    for f in ("tour_pos", "goal_m", "entries", "via_m", "via_from", "entry_via_m"):
        x, y = getattr(a, f), getattr(b, f)
        assert (x is None) == (y is None), f
        if x is not None:
            assert np.asarray(x).dtype == np.asarray(y).dtype, f
            np.testing.assert_array_equal(x, y, err_msg=f)  # bit for bit, NaN where NaN
    assert a.length_m == b.length_m and a.source == b.source


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    sc = make_scenario()
    tour = mission_tour(WorldModel.from_scenario(sc), TSPN)
    path = tmp_path_factory.mktemp("plan") / "plan.json"
    write_plan(path, sc, TSPN, tour, policy="test")
    return sc, tour, path


def test_the_plan_file_gives_back_the_tour_exactly(planned):
    sc, tour, path = planned
    _same(load_plan(path, sc, TSPN), tour)
    doc = json.loads(path.read_text())
    assert doc["kind"] == "fleet_tour" and doc["targets"]["tour"] == "tspn" and len(doc["tour"]["entries"]) == 4


def test_via_paths_and_entry_routes_round_trip_with_their_gaps():
    S, U = 5, 2
    rng = np.random.default_rng(0)
    via = rng.normal(size=(S, 3, 2)) * 100.0
    via[[0, 3]] = np.nan  # no path
    via[1, 2:] = np.nan  # a path of two points
    entry = rng.normal(size=(U, 2, 2)) * 50.0
    entry[1, 1] = np.nan
    tour = FleetTour(
        rng.random(S),
        1234.5678901234,
        rng.normal(size=(S, 2)),
        np.array([1, 4]),
        "cycle plan",
        via,
        np.array([-1, 0, 1, -1, 3]),
        entry,
    )
    doc = json.loads(json.dumps(tour_to_dict(tour), allow_nan=False))
    assert doc["via_m"][0] is None and len(doc["via_m"][1]) == 2 and len(doc["entry_via_m"][1]) == 1
    _same(tour_from_dict(doc, S, U), tour)
    with pytest.raises(ValueError, match="tour.entries has shape"):
        tour_from_dict(doc, S, 3)
    with pytest.raises(ValueError, match="tour.entry_via_m must list 2 entries"):
        tour_from_dict({**doc, "entry_via_m": doc["entry_via_m"][:1]}, S, U)
    with pytest.raises(ValueError, match="tour.via_m entries must be null or 1..64"):
        tour_from_dict({**doc, "via_m": [[[0.0, 0.0]] * 65] + doc["via_m"][1:]}, S, U)
    # a format-1 via point ([x, y]) is a one-point path
    one = tour_from_dict({**doc, "via_m": [None, [1.0, 2.0], None, None, [3.0, 4.0]]}, S, U)
    assert one.via_m.shape == (S, 1, 2) and one.via_m[1, 0].tolist() == [1.0, 2.0]


def test_the_mission_tour_is_the_one_the_driver_plans(planned):
    sc, tour, _ = planned
    model = WorldModel.from_scenario(sc)
    d = FleetDriver(model, 1, TSPN)
    d.reset_tours(layout_tours(model, model.sensor_layout()[None], model.start_pos_m[None], TSPN), TourTeacher())
    np.testing.assert_array_equal(d.tour_pos[0], tour.tour_pos)
    np.testing.assert_array_equal(d.entry_sensor[0], tour.entries)
    np.testing.assert_array_equal(d.layer.goal_m[0], tour.goal_m)


def test_a_plan_for_another_mission_is_refused_naming_what_differs(planned, tmp_path):
    sc, _tour, path = planned
    with pytest.raises(
        ValueError,
        match=rf"{path} was planned for another scenario .*sensors.layout_seed: plan 0, "
        "mission 5",
    ):
        load_plan(path, make_scenario("sensors.layout_seed=5"), TSPN)
    with pytest.raises(
        ValueError,
        match=rf"{path} was planned with other target settings .*targets.tour: plan "
        "'tspn', policy 'best'",
    ):
        load_plan(path, sc, dataclasses.replace(TSPN, tour="best"))
    doc = json.loads(path.read_text())
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps({**doc, "scenario": {**doc["scenario"], "name": "other"}}))
    with pytest.raises(ValueError, match="does not match its scenario_digest"):
        load_plan(edited, sc, TSPN)
    edited.write_text(json.dumps({**doc, "format": 9}))
    with pytest.raises(ValueError, match="plan format 9"):
        load_plan(edited, sc, TSPN)
    edited.write_text(json.dumps({**doc, "tour": {**doc["tour"], "entries": [0, 1, 2, 99]}}))
    with pytest.raises(ValueError, match=r"tour.entries must be sensor indices"):
        load_plan(edited, sc, TSPN)
    edited.write_text("{")
    with pytest.raises(ValueError, match="not a plan file"):
        load_plan(edited, sc, TSPN)
    with pytest.raises(ValueError, match="plan file not found"):
        load_plan(tmp_path / "absent.json", sc, TSPN)
