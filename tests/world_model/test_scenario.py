"""Scenario loading: Table III values, assumptions as fields, errors that name the field."""

import numpy as np
import pytest

from tests.conftest import PAPER_TOML, make_scenario, paper_dict
from world_model import load_scenario, scenario_from_dict


def test_paper_toml_reproduces_table_iii():
    sc = load_scenario(PAPER_TOML)
    assert (sc.uav.count, sc.sensors.count, sc.laser.count) == (4, 50, 10)
    assert sc.laser.charging_radius_m == 250.0 and sc.uav.altitude_m == 80.0
    assert sc.uav.speed_mps == 5.0 and sc.time.slot_s == 1.0
    assert sc.uav.capacity_j == 30000.0 and sc.uav.initial_energy_fraction == 0.6
    assert sc.uav.start_positions_m == ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    assert sc.laser.power_w == 1000.0 and sc.laser.efficiency == 0.15 and sc.laser.attenuation_per_m == 1e-6
    assert sc.channel.snr_ref_db == 80.0
    r = sc.rotor
    assert (r.rotor_disc_area_m2, r.fuselage_drag_ratio, r.air_density_kgpm3, r.rotor_solidity) == (0.1256, 0.5009, 1.225, 0.1248)
    assert (r.blade_profile_power_w, r.induced_power_w, r.tip_speed_mps, r.mean_induced_velocity_mps) == (
        14.7517,
        41.5409,
        80.0,
        5.0463,
    )
    assert sc.area.radius_m == 2 * sc.laser.charging_radius_m  # constraint (f)
    assert len(sc.laser.lbd_positions_m()) == 10


def test_overrides_apply_and_parse_toml_literals():
    sc = make_scenario(
        "laser.efficiency=0.25",
        "sensors.layout=per_episode",
        "actions.allow_hold=true",
        "uav.start_positions_m=[[0,0],[10,0],[0,10],[10,10]]",
    )
    assert sc.laser.efficiency == 0.25
    assert sc.sensors.layout == "per_episode"
    assert sc.actions.allow_hold is True
    assert sc.uav.start_positions_m[3] == (10.0, 10.0)


def test_a_new_fleet_size_without_starts_flies_from_the_training_ring():
    sc = make_scenario("uav.count=16")
    pos = np.array(sc.uav.start_positions_m)
    assert pos.shape == (16, 2)
    radius = np.hypot(pos[:, 0], pos[:, 1])
    # neighbours 1.5 separations apart: chord 2 r sin(pi / 16) = 1.5 m
    np.testing.assert_allclose(radius, 1.5 / (2 * np.sin(np.pi / 16)), rtol=1e-12)
    chords = np.hypot(*(pos - np.roll(pos, 1, axis=0)).T)
    np.testing.assert_allclose(chords, 1.5, rtol=1e-12)
    np.testing.assert_allclose(np.degrees(np.arctan2(pos[:, 1], pos[:, 0])) % 360, np.arange(16) * 22.5, atol=1e-9)
    # small fleets: the 2 m ring; the separation and the centre are the scenario's
    two = np.array(make_scenario("uav.count=2", "uav.min_separation_m=0.5").uav.start_positions_m)
    np.testing.assert_allclose(two, [[2.0, 0.0], [-2.0, 0.0]], atol=1e-12)
    wide = np.array(make_scenario("uav.count=8", "uav.min_separation_m=4", "area.center_m=[10,-5]").uav.start_positions_m)
    np.testing.assert_allclose(np.hypot(wide[:, 0] - 10, wide[:, 1] + 5), 6.0 / (2 * np.sin(np.pi / 8)), rtol=1e-12)
    # the file's own starts stay where they fit, and given starts are never replaced
    assert make_scenario("uav.count=4").uav.start_positions_m == ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))
    assert make_scenario("uav.count=1", "uav.start_positions_m=[[7,7]]").uav.start_positions_m == ((7.0, 7.0),)
    # a malformed file is still named by the validation, not by the ring
    bad = paper_dict()
    bad["uav"]["start_positions_m"] = 5
    with pytest.raises(ValueError, match="uav.start_positions_m"):
        scenario_from_dict(bad, ["uav.count=3"])
    bad = paper_dict()
    bad["area"]["center_m"] = "middle"
    with pytest.raises(ValueError, match="area.center_m"):
        scenario_from_dict(bad, ["uav.count=6"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("uav.speed_mps=-1", "uav.speed_mps = -1.0"),
        ("laser.efficiency=0", "laser.efficiency = 0.0"),
        ("laser.efficiency=1.5", "laser.efficiency = 1.5"),
        ("uav.count=3;uav.start_positions_m=[[1.0,0.0]]", "uav.start_positions_m = ((1.0, 0.0),): needs one"),
        ("sensors.layout=grid", "sensors.layout = 'grid'"),
        ("uav.min_separation_m=1.5", "UAVs 0 and 2 start only 1.414 m apart"),
        ("time.episode_slots=0", "time.episode_slots = 0"),
        ("sensors.faulty_ids=[3]", "sensors.faulty_from_slot"),
        ("sensors.faulty_ids=[50];sensors.faulty_from_slot=[0]", "sensors.faulty_ids[0] = 50"),
        ("sensors.faulty_ids=[1];sensors.faulty_from_slot=[601]", "sensors.faulty_from_slot[0] = 601"),
        ("uav.capacity_j=nan", "uav.capacity_j = nan"),
        ("uav.speed_mps=fast", "uav.speed_mps = 'fast': must be a number"),
        ("uav.count=true", "uav.count = True: must be an integer"),
        ("rotor.tip_speed_mps=0", "rotor.tip_speed_mps = 0.0"),
    ],
)
def test_invalid_values_name_the_field(override, message):
    with pytest.raises(ValueError) as err:
        make_scenario(*override.split(";"))
    assert message in str(err.value)


def test_unknown_keys_are_rejected():
    data = paper_dict()
    data["uav"]["sped_mps"] = 5.0
    with pytest.raises(ValueError, match=r"uav\.sped_mps: unknown key"):
        scenario_from_dict(data)
    with pytest.raises(ValueError, match=r"^colour: unknown key"):
        scenario_from_dict({"colour": "red"})


def test_sensor_outside_the_area_is_rejected():
    with pytest.raises(ValueError, match=r"sensors\.positions_m\[1\] = \(600\.0, 0\.0\): lies outside"):
        make_scenario("sensors.count=2", "sensors.positions_m=[[0,0],[600,0]]")


def test_bad_override_syntax():
    with pytest.raises(ValueError, match="expected key=value"):
        make_scenario("laser.efficiency")
    with pytest.raises(ValueError, match="is not a table"):
        make_scenario("name.x=1")


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ValueError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[uav\ncount = 4")
    with pytest.raises(ValueError, match="invalid TOML"):
        load_scenario(bad)
