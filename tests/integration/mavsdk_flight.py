"""The MAVSDK ground station of test_gcs.py: one flight against `lbdsil world --gcs`, step by step.

Every step writes one JSON row ({"step": ..., "t_s": ..., what it saw}); test_gcs.py checks them.
Every wait is bounded; an exception is written as an "error" row naming the failing step.

    python -m tests.integration.mavsdk_flight PORT REPORT    # MAVSDK on udpin://127.0.0.1:PORT
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time

from tests.integration.mavsdk_calls import system_1, until

HOME_ALT_M = 488.0  # sil.vehicle.Home's default
TAKEOFF_M, GOTO_M, NORTH_M, SPEED_MPS = 30.0, 40.0, 100.0, 8.0
WPNAV_CMPS = 600.0  # set_param_float: the AUTO legs' speed
MISSION_M = 40.0  # the mission's waypoints: above home
WAYPOINTS_NE_M = ((60.0, 0.0), (60.0, 60.0), (0.0, 60.0))
FENCE_NE_M, FENCE_RADIUS_M = (-80.0, -80.0), 30.0  # an exclusion circle, away from the waypoints


async def step(coro, timeout_s: float = 10.0):
    """One MAVSDK call, bounded in time."""
    return await asyncio.wait_for(coro, timeout_s)


def _ne_to_latlon(home, north_m: float, east_m: float) -> tuple[float, float]:
    lat = home.latitude_deg + math.degrees(north_m / 6378137.0)
    lon = home.longitude_deg + math.degrees(east_m / (6378137.0 * math.cos(math.radians(home.latitude_deg))))
    return lat, lon


class Report:
    """One JSON line per step, stamped with the wall seconds since the client started."""

    def __init__(self, out):
        self.out, self.t0 = out, time.monotonic()

    def __call__(self, step: str, **data) -> None:
        self.out.write(json.dumps({"step": step, "t_s": round(time.monotonic() - self.t0, 2), **data}) + "\n")
        self.out.flush()


class Station:
    """The discovered system's plugins, the report, and the probes several steps wait on."""

    def __init__(self, system, log: Report):
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.system, self.log = system, log
        self.tel, self.action, self.offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

    async def mode_is(self, name: str) -> bool:
        return (await self.tel.flight_mode()).name == name

    async def at_height(self, alt_m: float):
        p = await self.tel.position()
        return p if abs(p.relative_altitude_m - alt_m) < 0.3 else None


async def fly(port: int, out) -> None:
    from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk

    log = Report(out)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await step(sdk.add_any_connection(f"udpin://127.0.0.1:{port}"))
        system = await until(lambda: system_1(sdk), 20.0, "system 1 discovered")
        log("connected", autopilot=Autopilot(int(await system.autopilot_type())).name)
        st = Station(system, log)
        home = await _healthy(st)
        await _take_off(st)
        await _goto_location(st, home)
        await _hold(st)
        await _offboard(st)
        await step(st.action.return_to_launch())
        p = await until(lambda: st.at_height(80.0), 20.0, "RTL climb to the mission altitude")
        log("rtl", mode=(await st.tel.flight_mode()).name, relative_alt_m=p.relative_altitude_m)
        await fly_mission(st, home)
        await _land(st)
        log("done")
    except Exception as exc:  # the test shows the failing step
        log("error", error=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        sdk.destroy()


async def _healthy(st: Station):
    """Waits for the health MAVSDK's examples wait for; returns home."""
    tel = st.tel

    async def healthy():
        h = await tel.health()
        return h if await tel.health_all_ok() and h.is_armable else None

    health = await until(healthy, 15.0, "health all OK and armable")
    gps, heading = await tel.gps_info(), await tel.heading()
    st.log(
        "health",
        health={k: bool(getattr(health, k)) for k in dir(health) if k.startswith("is_")},
        all_ok=await tel.health_all_ok(),
        fix=gps.fix_type.name,
        satellites=gps.num_satellites,
        heading_deg=heading.heading_deg,
    )
    return await tel.home()


async def _take_off(st: Station) -> None:
    await step(st.action.set_takeoff_altitude(TAKEOFF_M))
    await step(st.action.arm())
    await step(st.action.takeoff())
    p = await until(lambda: st.at_height(TAKEOFF_M), 20.0, "takeoff altitude")
    st.log("takeoff", relative_alt_m=p.relative_altitude_m)


async def _goto_location(st: Station, home) -> None:
    """NORTH_M north of home at an altitude above mean sea level, at SPEED_MPS."""
    tel = st.tel
    await step(st.action.set_current_speed(SPEED_MPS))
    lat = home.latitude_deg + math.degrees(NORTH_M / 6378137.0)
    await step(st.action.goto_location(lat, home.longitude_deg, HOME_ALT_M + GOTO_M, 0.0))
    max_north, ground_speed = 0.0, 0.0

    async def arrived():
        nonlocal max_north, ground_speed
        pv = await tel.position_velocity_ned()
        max_north = max(max_north, pv.velocity.north_m_s)
        ground_speed = max(ground_speed, (await tel.raw_gps()).velocity_m_s)
        close = abs(pv.position.north_m - NORTH_M) < 0.5 and abs(pv.position.down_m + GOTO_M) < 0.3
        return pv if close else None

    pv = await until(arrived, 20.0, "goto_location target")
    p = await tel.position()
    st.log(
        "goto_location",
        north_m=pv.position.north_m,
        east_m=pv.position.east_m,
        relative_alt_m=p.relative_altitude_m,
        absolute_alt_m=p.absolute_altitude_m,
        max_north_mps=max_north,
        ground_speed_mps=ground_speed,
        heading_deg=(await tel.heading()).heading_deg,
        mode=(await tel.flight_mode()).name,
    )


async def _hold(st: Station) -> None:
    tel = st.tel
    await step(st.action.hold())
    await until(lambda: st.mode_is("HOLD"), 5.0, "HOLD mode")
    before = (await tel.position_velocity_ned()).position
    await asyncio.sleep(1.0)  # 5 s of the world's time
    pv = await tel.position_velocity_ned()
    drift = math.hypot(pv.position.north_m - before.north_m, pv.position.east_m - before.east_m)
    st.log(
        "hold",
        mode=(await tel.flight_mode()).name,
        drift_m=drift,
        speed_mps=math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s),
    )


async def _offboard(st: Station) -> None:
    """An offboard position target 30 m east, facing east; then offboard stopped (back to HOLD)."""
    from mavsdk.asyncio.plugins.offboard import PositionNedYaw

    tel = st.tel
    await step(st.offboard.set_position_ned(PositionNedYaw(NORTH_M, 30.0, -GOTO_M, 90.0)))
    await step(st.offboard.start())

    async def offboard_there():
        pv = await tel.position_velocity_ned()
        h = (await tel.heading()).heading_deg
        return pv if abs(pv.position.east_m - 30.0) < 0.3 and abs(h - 90.0) < 2.0 else None

    pv = await until(offboard_there, 15.0, "offboard position target")
    st.log(
        "offboard",
        east_m=pv.position.east_m,
        heading_deg=(await tel.heading()).heading_deg,
        mode=(await tel.flight_mode()).name,
    )
    await step(st.offboard.stop())
    await until(lambda: st.mode_is("HOLD"), 5.0, "HOLD after offboard stop")
    st.log("offboard_stop", mode=(await tel.flight_mode()).name)


async def _land(st: Station) -> None:
    tel = st.tel
    await step(st.action.land())

    async def landed():
        return not await tel.armed() and not await tel.in_air()

    await until(landed, 25.0, "landed and disarmed")
    st.log("land", armed=await tel.armed(), in_air=await tel.in_air())


async def fly_mission(st: Station, home) -> None:
    """Params, a MissionRaw upload / download, the mission flown in AUTO at WPNAV_SPEED, a geofence that
    refuses a goto, the mission cleared."""
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.param import ParamAsync

    param, mission, geofence = ParamAsync(st.system), MissionRawAsync(st.system), GeofenceAsync(st.system)
    await _params(st, param)
    await _mission_upload(st, mission, home)
    await _mission_flown(st, mission, home)
    await _geofence(st, geofence, home)
    await step(mission.clear_mission())
    try:
        left: int | str = len(await step(mission.download_mission()))
    except Exception as exc:  # MAVSDK may call an empty list an error
        left = f"{type(exc).__name__}: {exc}"
    st.log("mission_clear", downloaded=left)
    await step(geofence.clear_geofence())


async def _params(st: Station, param) -> None:
    """WPNAV_SPEED set and read back; LBD_RADIUS (read-only) refused."""
    await step(param.set_param_float("WPNAV_SPEED", WPNAV_CMPS))
    wpnav = await step(param.get_param_float("WPNAV_SPEED"))
    try:  # physics: the echo keeps the value, MAVSDK reports an error
        await step(param.set_param_float("LBD_RADIUS", 5.0), 15.0)
        read_only_error = ""
    except Exception as exc:
        read_only_error = f"{type(exc).__name__}: {exc}"
    st.log(
        "params", wpnav_speed=wpnav, read_only_error=read_only_error, lbd_radius=await step(param.get_param_float("LBD_RADIUS"))
    )


async def _mission_upload(st: Station, mission, home) -> None:
    """Home (item 0), a takeoff, WAYPOINTS_NE_M at MISSION_M, RTL: uploaded and downloaded."""
    from mavsdk.plugins.mission_raw import MissionItem

    rel, nav = 6, 16  # MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, MAV_CMD_NAV_WAYPOINT
    hx, hy = int(round(home.latitude_deg * 1e7)), int(round(home.longitude_deg * 1e7))
    items = [
        MissionItem(0, 0, nav, 0, 1, 0.0, 0.0, 0.0, 0.0, hx, hy, 0.0, 0),  # ArduPilot's item 0: home
        MissionItem(1, rel, 22, 1, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, TAKEOFF_M, 0),
    ]  # NAV_TAKEOFF (flying: done)
    for k, (n, e) in enumerate(WAYPOINTS_NE_M):
        lat, lon = _ne_to_latlon(home, n, e)
        items.append(
            MissionItem(
                2 + k, rel, nav, 0, 1, 0.0, 0.0, 0.0, float("nan"), int(round(lat * 1e7)), int(round(lon * 1e7)), MISSION_M, 0
            )
        )
    items.append(MissionItem(5, 2, 20, 0, 1, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0, 0))  # NAV_RETURN_TO_LAUNCH
    await step(mission.upload_mission(items))
    got = await step(mission.download_mission())

    def key(it):
        return [it.seq, it.frame, it.command, it.x, it.y, round(it.z, 3)]

    st.log("mission_upload", uploaded=[key(it) for it in items], downloaded=[key(it) for it in got])


async def _mission_flown(st: Station, mission, home) -> None:
    """The mission in AUTO: which waypoints were passed within 1 m, the top speed, the progress."""
    tel = st.tel
    await step(mission.start_mission())
    await until(lambda: st.mode_is("MISSION"), 5.0, "MISSION (AUTO) mode")
    targets = [_ne_to_latlon(home, n, e) for n, e in WAYPOINTS_NE_M]
    visited, max_speed, current_max, total = [False] * 3, 0.0, 0, 0

    async def finished():
        nonlocal max_speed, current_max, total
        pv = await tel.position_velocity_ned()
        for k, (n, e) in enumerate(WAYPOINTS_NE_M):
            visited[k] |= math.hypot(pv.position.north_m - n, pv.position.east_m - e) < 1.0
        max_speed = max(max_speed, math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s))
        progress = await mission.mission_progress()
        current_max, total = max(current_max, progress.current), progress.total
        return await mission.is_mission_finished()

    await until(finished, 30.0, "mission finished")
    st.log(
        "mission_flown",
        finished=True,
        visited=visited,
        max_speed_mps=max_speed,
        progress_current_max=current_max,
        progress_total=total,
        mode=(await tel.flight_mode()).name,
        waypoints=targets,
    )


async def _geofence(st: Station, geofence, home) -> None:
    """An exclusion circle: a goto into it refused, one beside it accepted."""
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point

    lat, lon = _ne_to_latlon(home, *FENCE_NE_M)
    circle = Circle(Point(lat, lon), FENCE_RADIUS_M, FenceType.EXCLUSION)
    await step(geofence.upload_geofence(GeofenceData([], [circle])))
    try:
        await step(st.action.goto_location(lat, lon, HOME_ALT_M + MISSION_M, 0.0))
        inside = "accepted"
    except Exception as exc:
        inside = f"{type(exc).__name__}: {exc}"
    lat2, lon2 = _ne_to_latlon(home, FENCE_NE_M[0], FENCE_NE_M[1] + 3 * FENCE_RADIUS_M)
    await step(st.action.goto_location(lat2, lon2, HOME_ALT_M + MISSION_M, 0.0))
    st.log("geofence", goto_inside_exclusion=inside, goto_outside_ok=True)


if __name__ == "__main__":
    with open(sys.argv[2], "w") as report:
        asyncio.run(fly(int(sys.argv[1]), report))
