"""ArduCopter's numbers that both ends of the link use: flight modes, landed states, type masks.

Mode numbers follow ArduCopter (STABILIZE 0, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9, POSHOLD 16,
BRAKE 17) so that ground stations and SDKs that know ArduPilot name them correctly; the emulated autopilot (`sil.autopilot`)
and the runtime process (`policy_runtime.process`) take them from here.
"""

from __future__ import annotations

from enum import IntEnum


class Mode(IntEnum):
    """ArduCopter custom_mode values."""

    STABILIZE = 0
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


HOLD_MODES = (Mode.LOITER, Mode.POSHOLD, Mode.BRAKE)
"""Modes in which a multicopter holds where it is (MAVSDK's hold() is BRAKE or LOITER, QGroundControl's pause BRAKE)."""


class Landed(IntEnum):
    """MAV_LANDED_STATE values."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


POSITION_ONLY_MASK = 0b110111111000
"""SET_POSITION_TARGET_* type_mask: use x, y, z only (ignore velocity, acceleration, yaw, yaw rate)."""

COMPANION_SYSID_BASE = 190
"""System id base of the policy runtimes (companion computers): 190 + UAV sysid stays below 255."""
MAX_VEHICLES = 254
"""Vehicles of one session: MAVLink's system id is one byte (0 is broadcast, 255 the ground station's)."""
MAX_COMPANION_VEHICLES = 255 - COMPANION_SYSID_BASE - 1
"""Vehicles with a policy runtime each (its system id 190 + sysid must stay below 255): 64."""

CUSTOM_MODE_ENABLED = 1
"""MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: param 1 of DO_SET_MODE when param 2 is an ArduCopter mode."""
