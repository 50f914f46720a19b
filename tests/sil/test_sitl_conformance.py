"""The differential conformance suite (`sil/conformance.py`, `lbdsil conformance`): every scripted
conversation played against one real ArduCopter SITL (../shared/sitl/arducopter, speedup 10) and
against the emulated vehicle; no difference outside the documented deliberate list."""

import pytest

from sil.arducopter import checkout_sitl_binary
from sil.conformance import CASES, DELIBERATE, compare, play, run_suite
from sil.conformance_link import EmulatedLink

BINARY = checkout_sitl_binary()
needs_sitl = pytest.mark.skipif(not BINARY.is_file(), reason=f"no ArduCopter SITL binary at {BINARY}")


@pytest.fixture(scope="module")
def report():
    return run_suite(BINARY, speedup=10.0)


@needs_sitl
def test_the_emulated_vehicle_answers_as_arducopter_outside_the_deliberate_list(report):
    assert report["cases"] == len(CASES) >= 50
    assert report["mismatch"] == [], "\n".join(
        f"{d['case']}.{d['key']}: ArduCopter {d['sitl']!r}, emulated {d['emulated']!r}" for d in report["mismatch"]
    )
    assert report["match"] + len({d["case"] for d in report["deliberate"]}) >= report["cases"]
    for d in report["deliberate"]:  # each one is real: ArduCopter did answer otherwise
        assert d["sitl"] != d["emulated"] and d["why"]


@needs_sitl
def test_a_changed_emulation_makes_cases_fail(report, monkeypatch):
    """The emulation answering a refused command with DENIED (as it did before the suite found that
    ArduCopter says FAILED) is caught by the cases that refuse something."""
    from sil.vehicle import MavlinkFleet

    ack = MavlinkFleet._ack

    def denying_ack(self, u, cmd, result, *rest):
        return ack(self, u, cmd, self.m.MAV_RESULT_DENIED if result == self.m.MAV_RESULT_FAILED else result, *rest)

    monkeypatch.setattr(MavlinkFleet, "_ack", denying_ack)
    names = ("takeoff_not_armed", "disarm_in_the_air", "unknown_mode_number", "takeoff_outside_guided")
    emulated = play(EmulatedLink, [c for c in CASES if c.name in names])
    diff = compare({n: report["observations"]["sitl"][n] for n in names}, emulated)
    assert diff["match"] == 0 and {(d["case"], d["sitl"], d["emulated"]) for d in diff["mismatch"]} >= {
        ("takeoff_not_armed", "FAILED", "DENIED"),
        ("disarm_in_the_air", "FAILED", "DENIED"),
    }


def test_compare_keeps_deliberate_differences_apart_and_ignores_notes():
    sitl = {"a": {"ack": "FAILED", "_texts": ["x"]}, "takeoff_altitude_nan": {"vehicle_died": True}}
    emulated = {"a": {"ack": "DENIED", "_texts": []}, "takeoff_altitude_nan": {"ack": "FAILED"}}
    diff = compare(sitl, emulated)
    assert diff["cases"] == 2 and diff["match"] == 1
    assert diff["mismatch"] == [{"case": "a", "key": "ack", "sitl": "FAILED", "emulated": "DENIED"}]
    assert {d["key"] for d in diff["deliberate"]} == {"ack", "vehicle_died"}
    assert all(k.split(".")[0] in {c.name for c in CASES} for k in DELIBERATE)


def test_the_cli_names_an_unknown_case(capsys):
    from lbdsil.cli import main

    assert main(["conformance", "--cases", "takeoff_in_guided,no_such_case"]) == 2
    assert "unknown case(s) no_such_case" in capsys.readouterr().err
