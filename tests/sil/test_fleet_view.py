"""`sil.fleet_view.FleetView` names what the handler modules use of `sil.vehicle.MavlinkFleet`, and a real
`MavlinkFleet` has all of it (mypy checks the types where `sil.vehicle` hands itself to the handlers)."""

import inspect
import re
from pathlib import Path

import numpy as np
import pytest

from sil.autopilot import Fleet
from sil.fleet_view import FleetView, HomeFrame, LinkCounters, LinkView
from sil.vehicle import MavlinkFleet
from tests.conftest import make_scenario
from world_model import WorldModel

SIL = Path(__file__).resolve().parents[2] / "sil"
HANDLER_MODULES = ("messages", "commands", "guided", "mission_link", "params", "telemetry")
_PROTOCOL_MACHINERY = {"_abc_impl", "_is_protocol", "_is_runtime_protocol"}


def protocol_members(proto: type) -> set[str]:
    """The attributes and methods a Protocol declares (annotations, properties, functions)."""
    names = set(vars(proto).get("__annotations__", {})) | set(vars(proto))
    return {n for n in names if not (n.startswith("__") and n.endswith("__"))} - _PROTOCOL_MACHINERY


def protocol_methods(proto: type) -> set[str]:
    return {n for n in protocol_members(proto) if inspect.isfunction(vars(proto).get(n))}


@pytest.fixture
def mf():
    sc = make_scenario()
    return MavlinkFleet(Fleet(WorldModel.from_scenario(sc)))


def test_the_introspection_sees_every_kind_of_member():
    # so that the checks below could fail: data members, properties and methods are all counted
    assert {"unknown_commands", "ignored_targets"} <= protocol_members(LinkCounters)
    assert {"fleet", "links", "hover_w", "_pending_requests", "_pack", "_reject", "statustext"} <= protocol_members(FleetView)
    assert protocol_methods(FleetView) == {"_pack", "_ack", "statustext", "_reject", "_cruise"}
    assert protocol_methods(HomeFrame) == {"to_geodetic", "to_local"}


def test_a_mavlink_fleet_has_every_member_the_protocols_name(mf):
    for proto, obj in (
        (FleetView, mf),
        (HomeFrame, mf.home),
        (LinkView, mf.links[0]),
        (LinkCounters, mf.links[0].stats),
    ):
        missing = sorted(n for n in protocol_members(proto) if not hasattr(obj, n))
        assert not missing, f"{type(obj).__name__} lacks {proto.__name__}'s {missing}"
        not_callable = sorted(n for n in protocol_methods(proto) if not callable(getattr(obj, n)))
        assert not not_callable, f"{type(obj).__name__}'s {not_callable} are not methods"


def test_the_members_hold_what_their_docstrings_say(mf):
    assert len(mf.links) == len(mf.missions) == len(mf.last_target_ms) == len(mf.fleet.vehicles)
    assert mf.links[0].intervals_s["HEARTBEAT"] == mf.default_intervals_s["HEARTBEAT"] == 1.0
    assert mf.command_handlers[int(mf.m.MAV_CMD_COMPONENT_ARM_DISARM)].__name__ == "_arm"
    lat_deg, lon_deg = mf.home.to_geodetic(0.0, 0.0)
    assert (lat_deg, lon_deg) == (mf.home.lat_deg, mf.home.lon_deg)
    assert np.allclose(mf.home.to_local(*mf.home.to_geodetic(120.0, -40.0)), (120.0, -40.0))
    assert mf.hover_w > 0 and mf.sensors > 0 and mf.gps_noise_m == 0.0


def test_every_fleet_view_member_is_used_by_a_handler():
    # the protocol names exactly what the handlers use (mypy refuses a use it does not name)
    sources = "\n".join((SIL / f"{name}.py").read_text() for name in HANDLER_MODULES)
    used = set(re.findall(r"\bmf\.(\w+)", sources))
    assert protocol_members(FleetView) == used
