"""What the MAVLink handlers see of `sil.vehicle.MavlinkFleet`: the `FleetView` protocol.

The handler modules (`sil.messages`, `sil.commands`, `sil.guided`, `sil.mission_link`, `sil.params`,
`sil.telemetry`) take the fleet as their first argument, and `sil.vehicle` imports them, so they
cannot import `MavlinkFleet` back. They type it as `FleetView` instead, which names exactly the
members they use; `MavlinkFleet` satisfies it structurally (checked by mypy where `sil.vehicle`
passes itself to the handlers, and by tests/sil/test_fleet_view.py). A handler that needs another
member of the fleet adds it here first.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, MutableSequence, MutableSet, Sequence
from typing import Any, Protocol

from . import mission as ms
from .autopilot import Fleet
from .autopilot_state import Refusal, Result


class HomeFrame(Protocol):
    """The geodetic origin of the local frame (`sil.vehicle.Home`): x east / y north, m."""

    @property
    def lat_deg(self) -> float:
        """Latitude of the origin, degrees."""
        ...

    @property
    def lon_deg(self) -> float:
        """Longitude of the origin, degrees."""
        ...

    @property
    def alt_m(self) -> float:
        """Ground altitude above mean sea level at the origin, m (the terrain is flat at it)."""
        ...

    def to_geodetic(self, x_east_m: float, y_north_m: float) -> tuple[float, float]:
        """A local point (m east, m north of the origin) as (latitude, longitude) in degrees."""
        ...

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """A geodetic point (degrees) as (m east, m north) of the origin."""
        ...


class LinkCounters(Protocol):
    """The bad-input counters of one vehicle's link (`sil.vehicle.LinkStats`) the handlers add to."""

    unknown_commands: int
    """COMMAND_LONG/INT with a MAV_CMD not in the table, count."""
    rejected_commands: int
    """Commands, targets and mission items refused, count."""
    geofence_refusals: int
    """Of those, refused for leaving the flight area, count."""
    ignored_targets: int
    """Position targets outside GUIDED (ignored, as ArduCopter does), count."""


class LinkView(Protocol):
    """One vehicle's link (`sil.vehicle.VehicleLink`) as the handlers see it."""

    @property
    def stats(self) -> LinkCounters:
        """The link's counters."""
        ...

    @property
    def intervals_s(self) -> dict[str, float]:
        """Message name -> its stream interval, s (0 = not streamed); SET_MESSAGE_INTERVAL writes it."""
        ...


CommandHandler = Callable[["FleetView", Any], Result | list[bytes]]
"""`sil.commands.Handler`: (fleet, a `sil.commands.Call`) -> a `Result` or the frames of a whole answer."""


class FleetView(Protocol):
    """The members of `sil.vehicle.MavlinkFleet` the handler modules use. `u` is a vehicle's index
    (its system id - 1); frames are packed MAVLink2 bytes from that vehicle's system."""

    @property
    def m(self) -> Any:
        """The generated MAVLink dialect module (`wire.dialect.load()`): message classes and enums."""
        ...

    @property
    def fleet(self) -> Fleet:
        """The emulated autopilots the messages act on."""
        ...

    @property
    def home(self) -> HomeFrame:
        """The local frame's geodetic origin (every vehicle's home)."""
        ...

    @property
    def links(self) -> Sequence[LinkView]:
        """Per-vehicle link state, by vehicle index."""
        ...

    @property
    def missions(self) -> Sequence[ms.MissionStore]:
        """Per-vehicle mission / fence / rally stores, by vehicle index."""
        ...

    @property
    def command_handlers(self) -> Mapping[int, CommandHandler]:
        """MAV_CMD id -> its handler (`sil.commands.handlers_by_id`)."""
        ...

    @property
    def default_intervals_s(self) -> Mapping[str, float]:
        """Message name -> its default stream interval, s (what SET_MESSAGE_INTERVAL with 0 restores)."""
        ...

    @property
    def last_target_ms(self) -> MutableSequence[int]:
        """Per vehicle: time_boot_ms of its latest position target, ms (-1 = none yet; lockstep waits on it)."""
        ...

    @property
    def gps_noise_m(self) -> float:
        """Std of the noise on the reported positions, m (GPS_RAW_INT's accuracy)."""
        ...

    @property
    def epoch_unix_us(self) -> int:
        """UNIX time of simulated t = 0, us (SYSTEM_TIME)."""
        ...

    @property
    def sensors(self) -> int:
        """SYS_STATUS's present-sensors bitmask (MAV_SYS_STATUS_SENSOR bits)."""
        ...

    @property
    def hover_w(self) -> float:
        """Propulsion power in a hover, W (VFR_HUD's 50 % throttle)."""
        ...

    @property
    def _pending_requests(self) -> MutableSet[tuple[int, str]]:
        """(vehicle index, message name) asked for by REQUEST_MESSAGE, sent once on the next telemetry."""
        ...

    @property
    def _told_data_stream(self) -> MutableSequence[bool]:
        """Per vehicle: REQUEST_DATA_STREAM's refusal was told already (it is told once)."""
        ...

    def _pack(self, u: int, msg: Any) -> bytes:
        """Vehicle u's frame of `msg` (a dialect message), with its next sequence number (signed if signing is on)."""
        ...

    def _ack(self, u: int, command: int, result: int, target_system: int = 0, target_component: int = 0) -> bytes:
        """Vehicle u's COMMAND_ACK of `command` (a MAV_CMD or message id) with `result` (MAV_RESULT)."""
        ...

    def statustext(self, u: int, text: str, severity: int | None = None) -> bytes:
        """Vehicle u's STATUSTEXT (text cut to 50 bytes; severity a MAV_SEVERITY, None = WARNING)."""
        ...

    def _reject(self, u: int, reason: str, now_s: float | None = None, kind: Refusal = ...) -> list[bytes]:
        """A refused target, counted (by `kind`) and told by STATUSTEXT; at simulated time `now_s` (s) a
        repeat of the same reason within a second is not told again (None: always told)."""
        ...

    def _cruise(self, u: int) -> float | None:
        """Speed of a guided target to vehicle u, m/s: WPNAV_SPEED for a ground station's, None (the
        scenario speed) for its companion's."""
        ...
