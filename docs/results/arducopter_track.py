"""Record what a real ArduCopter flies for a scripted route of guided waypoints.

One ArduCopter SITL behind `sil.sitl_world.SitlWorld` (the launch's ArduCopter settings: WPNAV_SPEED
= cruise factor x v) takes off to ALT_M, then flies one of ROUTES_M (metres from its start, east/north,
~600 m each) as a companion computer would: one SET_POSITION_TARGET_LOCAL_NED
per waypoint, re-sent once per simulated second, the next one once the vehicle is within
ACCEPT_M of it. Every world sub-step is recorded (time, position, ground velocity, waypoint
index) to a JSON file that `tests/world_model/test_motion.py` replays through the emulated
autopilot's `--set dynamics.model=arducopter` model. Run from the checkout (needs ../shared/sitl/arducopter,
~2 min at speedup 2):

    .venv/bin/python docs/results/arducopter_track.py docs/results/tracks/arducopter-route.json [SPEEDUP [ROUTE]]

ROUTE: one of ROUTES_M ("route", the default, or "short").
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
from sitl_script import GuidedScript  # this folder

from sil.arducopter import ArduCopterConfig
from sil.sitl_world import SitlWorld
from sil.world import WorldConfig
from world_model.scenario import ScenarioRef

ALT_M = 20.0  # a short climb; the horizontal flight is what is recorded
ACCEPT_M = 2.0
ROUTES_M = {
    # ~630 m: 100 m legs, turns of 90 and 135 degrees
    "route": ((100.0, 0.0), (100.0, 100.0), (0.0, 100.0), (60.0, 40.0), (160.0, 40.0), (160.0, -60.0), (40.0, -20.0)),
    # ~600 m of short legs (15-60 m: the vehicle never reaches cruise on some), acute turns
    "short": (
        (30.0, 0.0),
        (30.0, 30.0),
        (0.0, 0.0),
        (50.0, -10.0),
        (80.0, 40.0),
        (20.0, 60.0),
        (35.0, 60.0),
        (35.0, 100.0),
        (-20.0, 80.0),
        (-30.0, 20.0),
        (10.0, 30.0),
        (60.0, 90.0),
        (110.0, 60.0),
        (90.0, 20.0),
    ),
}


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/results/tracks/arducopter-route.json")
    speedup = float(sys.argv[2]) if len(sys.argv) > 2 else 2.0
    route = sys.argv[3] if len(sys.argv) > 3 else "route"
    sc = ScenarioRef("scenarios/paper.toml", ("uav.count=1", f"uav.altitude_m={ALT_M}")).load()
    backend = ArduCopterConfig(autopilot="arducopter")
    with TemporaryDirectory() as scratch:
        world = SitlWorld(sc, WorldConfig(), backend, speedup, Path(scratch))
        try:
            doc = fly(world, np.array(ROUTES_M[route]))
        finally:
            world.close()
    doc |= {
        "route": route,
        "wpnav_speed_mps": backend.cruise_factor * sc.uav.speed_mps,
        "accept_m": ACCEPT_M,
        "alt_m": ALT_M,
        "sitl_version": world.sitl_report().get("version", ""),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc) + "\n")
    print(f"{out}: {len(doc['t_s'])} samples, {doc['t_s'][-1] - doc['t_s'][0]:.1f} s of flight")


def fly(world: SitlWorld, route_m: np.ndarray) -> dict:
    script = GuidedScript(world, ALT_M)
    script.take_off()
    goto, step, until = script.goto, script.step, script.until
    start = world.pos[0].copy()
    goto(start)  # hover where the climb ended, then record from rest
    until(lambda: float(np.hypot(*world.vel_en[0])) < 0.05)
    waypoints = start + route_m
    rec: dict[str, list] = {"t_s": [], "pos_m": [], "vel_mps": [], "waypoint": []}
    i, last_sent, t_start = 0, -1.0, time.monotonic()
    while i < len(waypoints) and time.monotonic() - t_start < 900:
        if world.now_s - last_sent >= 1.0:  # re-sent once per simulated second, as a runtime does
            goto(waypoints[i])
            last_sent = world.now_s
        if not step():
            continue
        pos, vel = world.pos[0].copy(), world.vel_en[0].copy()
        rec["t_s"].append(round(world.now_s, 4))
        rec["pos_m"].append([round(float(v), 4) for v in pos - start])
        rec["vel_mps"].append([round(float(v), 4) for v in vel])
        rec["waypoint"].append(i)
        if float(np.hypot(*(pos - waypoints[i]))) <= ACCEPT_M:
            i += 1
            last_sent = -1.0
    return {"route_m": route_m.tolist(), "dt_s": world.dt_s} | rec


if __name__ == "__main__":
    main()
