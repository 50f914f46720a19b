"""Differential conformance: scripted MAVLink conversations played against a real ArduCopter SITL and
against the emulated vehicle, through the same pymavlink client code, and the difference of what a
ground station or a companion computer would see.

A `Link` (`sil.conformance_link`) is one vehicle seen by a ground station: an ArduCopter SITL or an
emulated vehicle. A case is a function of a `Client` (the conversation) returning its observations:
COMMAND_ACK results, modes, armed states, parameter types and echoes, mission replies, message rates,
coarse motion; each family of cases has its module (`sil.conformance_commands`, `_messages`,
`_mission`, `_failsafes`). Each case starts from a vehicle on the ground, disarmed, in STABILIZE
(the SITL lands between cases; the emulation starts a new world); cases that need one in the air
take off themselves. `run_suite` plays every case on both and returns
`{"cases": N, "match": M, "deliberate": [...], "mismatch": [...]}`; `DELIBERATE` lists the differences
kept on purpose, with the reason (docs/protocol.md, "Conformance").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from tempfile import TemporaryDirectory

from . import conformance_commands, conformance_failsafes, conformance_messages, conformance_mission
from .conformance_link import Case, Client, EmulatedLink, Link, SitlLink, field_text

CASES: list[Case] = [
    *conformance_commands.CASES,
    *conformance_messages.CASES,
    *conformance_mission.CASES,
    *conformance_failsafes.CASES,
]
"""Every case, family by family (the failsafes last: they may leave a vehicle to be rebooted)."""


DELIBERATE: dict[str, str] = {
    "takeoff_altitude_nan.*": "ArduCopter SITL aborts (SIGABRT) on a NAV_TAKEOFF to NaN metres; the emulation "
    "refuses it with FAILED and a STATUSTEXT, as it refuses any bad altitude",
    "change_speed_not_a_number.*": "ArduCopter SITL aborts (SIGABRT) on a DO_CHANGE_SPEED to NaN m/s; the "
    "emulation refuses it with FAILED and a STATUSTEXT",
    "mission_upload_asks_for_items.request": "the emulation asks for items with MISSION_REQUEST_INT, as the "
    "MAVLink mission protocol says; ArduCopter still sends the "
    "deprecated MISSION_REQUEST. MAVSDK, MAVProxy and QGroundControl "
    "answer either with MISSION_ITEM_INT",
    "streams_on_the_ground.EXTENDED_SYS_STATE": "streamed at 1 Hz unasked, so that a ground station that never "
    "asks for it (MAVProxy's status) shows the landed state; "
    "ArduCopter sends it only once asked",
    "streams_on_the_ground.HOME_POSITION": "streamed every 5 s unasked (the home a ground station draws); "
    "ArduCopter sends it on request and when it changes",
    "param_set_out_of_range.echo_is_the_request": "the emulation refuses a value outside the parameter's range "
    "(it flies the value) and echoes the value in force with a "
    "STATUSTEXT saying why; ArduCopter stores whatever it is sent",
}
"""case.key (or case.*) -> why the emulation differs on purpose (docs/protocol.md, "Conformance")."""


@dataclass
class Outcome:
    case: str
    sitl: dict = field(default_factory=dict)
    emulated: dict = field(default_factory=dict)
    error: str = ""

    def differences(self) -> list[str]:
        keys = sorted(k for k in set(self.sitl) | set(self.emulated) if not k.startswith("_"))
        return [k for k in keys if self.sitl.get(k) != self.emulated.get(k)]


def play(make_link: Callable[[], Link], cases: list[Case]) -> dict[str, dict]:
    """Each case on a link from `make_link`, reset before it; its observations. A vehicle that dies
    (a SITL process that aborts) is a finding, `{"vehicle_died": True, "error": ...}`, and the next
    case gets a new one; a case that cannot run otherwise records `{"error": ...}`."""
    out: dict[str, dict] = {}
    link: Link | None = None
    try:
        for c in cases:
            try:
                if link is None:
                    link = make_link()
                link.reset()
                client = Client(link)
                out[c.name] = c.run(client)
                # what the vehicle said meanwhile, for people reading the report (not compared)
                out[c.name]["_texts"] = [field_text(x.text) for x in client.heard if x.get_type() == "STATUSTEXT"]
                if c.fresh_after:
                    link.close()
                    link = None
            except Exception as exc:  # a finding, not a crash of the suite
                out[c.name] = {"error": f"{type(exc).__name__}: {exc}"}
                if link is not None and not link.alive:
                    out[c.name]["vehicle_died"] = True
                    link.close()
                    link = None
    finally:
        if link is not None:
            link.close()
    return out


def compare(sitl: dict[str, dict], emulated: dict[str, dict]) -> dict:
    match, deliberate, mismatch = 0, [], []
    for name in sitl:
        o = Outcome(name, sitl[name], emulated.get(name, {}))
        diffs = o.differences()
        why = {d: DELIBERATE.get(f"{name}.{d}") or DELIBERATE.get(f"{name}.*") for d in diffs}
        kept = [d for d in diffs if why[d]]
        rest = [d for d in diffs if d not in kept]
        for d in kept:
            deliberate.append({"case": name, "key": d, "sitl": o.sitl.get(d), "emulated": o.emulated.get(d), "why": why[d]})
        for d in rest:
            mismatch.append({"case": name, "key": d, "sitl": o.sitl.get(d), "emulated": o.emulated.get(d)})
        if not rest:
            match += 1
    return {"cases": len(sitl), "match": match, "deliberate": deliberate, "mismatch": mismatch}


def run_suite(binary: Path, speedup: float = 10.0, names: list[str] | None = None) -> dict:
    """Every case (or those `names`) on one ArduCopter SITL and on the emulated vehicle; the comparison
    and both sides' observations."""
    cases = [c for c in CASES if names is None or c.name in names]
    with TemporaryDirectory(prefix="lbdsil-conformance-") as tmp:
        boots = iter(range(1000))
        sitl = play(lambda: SitlLink(binary, Path(tmp) / f"sitl-{next(boots)}", speedup), cases)
    emulated = play(EmulatedLink, cases)
    return compare(sitl, emulated) | {"observations": {"sitl": sitl, "emulated": emulated}}
