"""MAVSDK-Python's Action / Param / MissionRaw / Geofence calls, one after another, each outcome recorded.

Played against real ArduCopter and against `lbdsil world` by `test_mavsdk_conformance.py`, which
compares the outcomes call by call. Each call's outcome is "ok" (with the value it returned, where
that value is the vehicle's), the MAVSDK result name of its error (e.g. "COMMAND_DENIED",
"TIMEOUT"), or "NO_ANSWER" when the call did not return within its own deadline. Every wait is
bounded; the flight is a few dozen metres above and around home.

    python -m tests.integration.mavsdk_calls PORT REPORT [all|flight]    # MAVSDK on udpin://127.0.0.1:PORT
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import sys
import time

TAKEOFF_M = 20.0
NORTH_M = 30.0
CALL_TIMEOUT_S = 20.0  # longer than MAVSDK's own retries (3 x 0.5 s for commands, 3 x 3 s for params)


def _outcome(exc: BaseException) -> str:
    """The MAVSDK result name an error starts with ("TIMEOUT; origin: ...", "COMMAND_DENIED: ...")."""
    name = re.match(r"[A-Z][A-Z_]+", str(exc))
    return name.group(0) if name else type(exc).__name__


async def until(probe, timeout_s: float, what: str):
    """Poll the async `probe` until it returns something truthy; TimeoutError naming `what`.
    (Also the MAVSDK flight of test_gcs.py, tests/integration/mavsdk_flight.py.)"""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = await asyncio.wait_for(probe(), timeout_s)
        if got:
            return got
        await asyncio.sleep(0.05)
    raise TimeoutError(f"{what} (after {timeout_s:g} s)")


async def system_1(sdk):
    """System 1, once MAVSDK has discovered it and calls it connected (None before)."""
    for s in await sdk.get_systems():
        if await s.get_system_id() == 1 and await s.is_connected():
            return s
    return None


class Calls:
    """Runs MAVSDK calls one at a time and writes each one's outcome as a JSON row to `out`."""

    def __init__(self, out):
        self.out, self.t0 = out, time.monotonic()

    def log(self, name: str, **data) -> None:
        self.out.write(json.dumps({"call": name, "t_s": round(time.monotonic() - self.t0, 2), **data}) + "\n")
        self.out.flush()

    async def call(self, name: str, coro, value=None, again=None):
        """Run one call; log its outcome (and `value(result)` when it succeeded). `again`: a function
        that makes the same call anew, run once if the first one's exchange was lost (TIMEOUT or
        NO_ANSWER), as a user's ground station retries; the row then says what the first try got."""
        retried: dict = {}
        while True:
            try:
                got = await asyncio.wait_for(coro, CALL_TIMEOUT_S)
            except TimeoutError:
                outcome, detail = "NO_ANSWER", ""
            except Exception as exc:  # a MAVSDK error: its result is the outcome
                outcome, detail = _outcome(exc), str(exc)[:200]
            else:
                self.log(name, outcome="ok", **retried, **({"value": value(got)} if value is not None else {}))
                return got
            if outcome not in ("TIMEOUT", "NO_ANSWER") or again is None or retried:
                self.log(name, outcome=outcome, **retried, **({"detail": detail} if detail else {}))
                return None
            retried, coro = {"retried": outcome}, again()

    async def retried(self, name: str, make, value=None):
        """`call`, tried again once if its exchange was lost: `make` makes the call anew."""
        return await self.call(name, make(), value, again=make)


class Vehicle:
    """System 1's plugins, and the probes the scripts wait on."""

    def __init__(self, system):
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.geofence import GeofenceAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.tel, self.action = TelemetryAsync(system), ActionAsync(system)
        self.param, self.mission, self.fence = ParamAsync(system), MissionRawAsync(system), GeofenceAsync(system)

    async def armable(self) -> bool:
        return await self.tel.health_all_ok() and (await self.tel.health()).is_armable

    async def climbed(self) -> bool:
        return (await self.tel.position()).relative_altitude_m >= TAKEOFF_M - 1.0

    async def north_of_home(self) -> bool:
        return (await self.tel.position_velocity_ned()).position.north_m > NORTH_M - 2.0

    async def landed(self) -> bool:
        return not await self.tel.armed() and not await self.tel.in_air()


async def play(port: int, out, script: str = "all") -> None:
    """`script`: "all" (every call), or "flight" (what a user flies: params, a mission upload, arm,
    takeoff, goto, hold, RTL, land; each expected to succeed)."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    calls = Calls(out)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await asyncio.wait_for(sdk.add_any_connection(f"udpin://127.0.0.1:{port}"), 10.0)
        system = await until(lambda: system_1(sdk), 30.0, "system 1 discovered")
        v = Vehicle(system)
        await until(v.armable, 60.0, "health all OK and armable")
        home = await v.tel.home()
        calls.log("connected")
        if script == "flight":
            await flight(calls, v, home)
            return
        await _settings(calls.call, v)
        await _on_the_ground(calls.call, v, home)
        await _flying(calls.call, v, home)
        calls.log("landed")
        await calls.call("arm after landing", v.action.arm())
        await calls.call("disarm after landing", v.action.disarm())
        calls.log("done")
    except Exception as exc:  # a wait that timed out: the report shows where
        calls.log("error", outcome=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        sdk.destroy()


async def _settings(call, v: Vehicle) -> None:
    """Parameters by name, of both types, unknown, of the other type; the action plugin's settings."""
    param, action = v.param, v.action
    await call("get_param_float WPNAV_SPEED", param.get_param_float("WPNAV_SPEED"), lambda x: round(x))
    await call("set_param_float WPNAV_SPEED", param.set_param_float("WPNAV_SPEED", 600.0))
    await call("get_param_float WPNAV_SPEED after set", param.get_param_float("WPNAV_SPEED"), lambda x: round(x))
    await call("get_param_int RTL_ALT", param.get_param_int("RTL_ALT"))
    await call("set_param_int RTL_ALT", param.set_param_int("RTL_ALT", 3000))
    await call("get_param_float NO_SUCH_PARAM", param.get_param_float("NO_SUCH_PARAM"))
    await call("set_param_float NO_SUCH_PARAM", param.set_param_float("NO_SUCH_PARAM", 1.0))
    await call("get_param_int WPNAV_SPEED", param.get_param_int("WPNAV_SPEED"))
    # the action plugin's settings (parameters it maps to ArduPilot names)
    await call("get_return_to_launch_altitude", action.get_return_to_launch_altitude(), lambda x: round(x, 1))
    await call("set_return_to_launch_altitude", action.set_return_to_launch_altitude(30.0))
    await call("get_takeoff_altitude", action.get_takeoff_altitude(), lambda x: round(x, 1))
    await call("set_takeoff_altitude", action.set_takeoff_altitude(TAKEOFF_M))
    await call("get_takeoff_altitude after set", action.get_takeoff_altitude(), lambda x: round(x, 1))


async def _on_the_ground(call, v: Vehicle, home) -> None:
    """Disarmed on the ground: refused actions, a mission, a geofence, rally points."""
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point
    from mavsdk.plugins.mission_raw import MissionItem

    action, mission, fence = v.action, v.mission, v.fence
    await call("disarm on the ground", action.disarm())
    await call("takeoff disarmed", action.takeoff())
    await call("upload_mission", mission.upload_mission(_mission(home, MissionItem)))
    await call("download_mission", mission.download_mission(), lambda items: len(items))
    await call(
        "upload_geofence",
        fence.upload_geofence(
            GeofenceData([], [Circle(Point(home.latitude_deg, home.longitude_deg), 300.0, FenceType.INCLUSION)])
        ),
    )
    await call("download_geofence", mission.download_geofence(), lambda items: len(items))
    await call("clear_geofence", fence.clear_geofence())
    await call("download_rallypoints", mission.download_rallypoints(), lambda items: len(items))


async def _flying(call, v: Vehicle, home) -> None:
    """Arm, take off, refused actions in the air, goto, hold, orbit, the mission's controls, RTL, land."""
    from mavsdk.plugins.action import OrbitYawBehavior

    action, mission = v.action, v.mission
    await call("arm", action.arm())
    await call("arm armed", action.arm())
    await call("takeoff", action.takeoff())
    await until(v.climbed, 60.0, "takeoff altitude")
    await call("takeoff flying", action.takeoff())
    await call("disarm flying", action.disarm())
    await call("set_current_speed", action.set_current_speed(4.0))
    lat = home.latitude_deg + math.degrees(NORTH_M / 6378137.0)
    await call("goto_location", action.goto_location(lat, home.longitude_deg, home.absolute_altitude_m + TAKEOFF_M, 0.0))
    await until(v.north_of_home, 60.0, "goto_location target")
    await call("hold", action.hold())
    await call("do_orbit", action.do_orbit(10.0, 2.0, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, math.nan, math.nan, math.nan))
    await call("hold after orbit", action.hold())
    await call("set_current_mission_item", mission.set_current_mission_item(1))
    await call("start_mission", mission.start_mission())
    await asyncio.sleep(2.0)
    await call("pause_mission", mission.pause_mission())
    await call("clear_mission", mission.clear_mission())
    await call("download_mission after clear", mission.download_mission(), lambda items: len(items))
    await call("return_to_launch", action.return_to_launch())
    await asyncio.sleep(2.0)
    await call("land", action.land())
    await until(v.landed, 120.0, "landed and disarmed")


async def flight(calls: Calls, v: Vehicle, home) -> None:
    """What a user flies; each call is tried again once if its exchange was lost (every one of them
    is idempotent: the same parameter, the same mission, the same mode)."""
    from mavsdk.plugins.mission_raw import MissionItem

    retried, param, mission, action = calls.retried, v.param, v.mission, v.action
    await retried("set_param_float WPNAV_SPEED", lambda: param.set_param_float("WPNAV_SPEED", 600.0))
    await retried("get_param_float WPNAV_SPEED after set", lambda: param.get_param_float("WPNAV_SPEED"), lambda x: round(x))
    await retried("upload_mission", lambda: mission.upload_mission(_mission(home, MissionItem)))
    await retried("download_mission", mission.download_mission, lambda items: len(items))
    await retried("set_takeoff_altitude", lambda: action.set_takeoff_altitude(TAKEOFF_M))
    await retried("arm", action.arm)
    await retried("takeoff", action.takeoff)
    await until(v.climbed, 60.0, "takeoff altitude")
    lat = home.latitude_deg + math.degrees(NORTH_M / 6378137.0)
    await retried(
        "goto_location", lambda: action.goto_location(lat, home.longitude_deg, home.absolute_altitude_m + TAKEOFF_M, 0.0)
    )
    await until(v.north_of_home, 60.0, "goto_location target")
    await retried("hold", action.hold)
    await retried("return_to_launch", action.return_to_launch)
    await asyncio.sleep(2.0)
    await retried("land", action.land)
    await until(v.landed, 120.0, "landed and disarmed")
    calls.log("done")


def _mission(home, MissionItem) -> list:
    """ArduPilot's item 0 (home), a takeoff, a waypoint 40 m east of home at 20 m, RTL."""
    rel, nav = 6, 16  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT
    hx, hy = round(home.latitude_deg * 1e7), round(home.longitude_deg * 1e7)
    east = round((home.longitude_deg + math.degrees(40.0 / (6378137.0 * math.cos(math.radians(home.latitude_deg))))) * 1e7)
    return [
        MissionItem(0, 0, nav, 0, 1, 0.0, 0.0, 0.0, 0.0, hx, hy, 0.0, 0),
        MissionItem(1, rel, 22, 1, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, TAKEOFF_M, 0),
        MissionItem(2, rel, nav, 0, 1, 0.0, 0.0, 0.0, 0.0, hx, east, TAKEOFF_M, 0),
        MissionItem(3, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0),
    ]


if __name__ == "__main__":
    with open(sys.argv[2], "w") as report:
        asyncio.run(play(int(sys.argv[1]), report, sys.argv[3] if len(sys.argv) > 3 else "all"))
