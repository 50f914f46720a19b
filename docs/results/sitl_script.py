"""A scripted companion computer for one ArduCopter SITL behind `sil.sitl_world.SitlWorld`.

Shared by the experiment scripts in this folder (`arducopter_lead.py`, `arducopter_track.py`):
it sends what a runtime would send (COMMAND_LONG, SET_POSITION_TARGET_LOCAL_NED in the session's
frame) through the world, steps the world as fast as the SITL allows, and takes off in GUIDED.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from sil.sitl_world import SitlWorld

POSITION_ONLY = 0b110111111000  # SET_POSITION_TARGET type_mask: use x, y, z only


class GuidedScript:
    """Vehicle 1 of `world` (started here), flown at `alt_m` by a companion of system id 191."""

    def __init__(self, world: SitlWorld, alt_m: float):
        self.world, self.alt_m = world, alt_m
        world.start()
        self.m = world.mav.m
        self._companion = self.m.MAVLink(None, srcSystem=191, srcComponent=191)

    def send(self, msg) -> None:
        self.world.receive(0, msg.pack(self._companion))

    def command(self, cmd: int, *params: float) -> None:
        self.send(self.m.MAVLink_command_long_message(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params)))))

    def goto(self, en_m: np.ndarray) -> None:
        """A guided position target (east, north in the session's frame) at the script's altitude."""
        m = self.m
        self.send(
            m.MAVLink_set_position_target_local_ned_message(
                int(self.world.now_s * 1000),
                1,
                1,
                m.MAV_FRAME_LOCAL_NED,
                POSITION_ONLY,
                en_m[1],
                en_m[0],
                -self.alt_m,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )

    def step(self) -> bool:
        """One world sub-step if the SITL is ready for it (True), else an idle poll (False)."""
        if self.world.can_step():
            self.world.step()
            return True
        self.world.idle()
        time.sleep(self.world.dt_s / 20)
        return False

    def until(self, done: Callable[[], bool], timeout_s: float = 300.0) -> None:
        t0 = time.monotonic()
        while not done():
            if time.monotonic() - t0 > timeout_s:
                texts = list(self.world.vehicles[0].texts)
                raise TimeoutError(f"no progress in {timeout_s:.0f} s (ArduPilot: {texts})")
            self.step()

    def take_off(self) -> None:
        """GUIDED, armed, climbed to the script's altitude."""
        m, report = self.m, self.world.vehicles[0].report
        self.command(m.MAV_CMD_DO_SET_MODE, 1, 4)
        self.until(lambda: report.mode == 4)
        self.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.until(lambda: report.armed)
        self.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.alt_m)
        self.until(lambda: bool(self.world.fleet.at_altitude()[0]))
