"""The world process's settings (`lbdsil world`'s options): scenario, link, clock, impairments,
recordings, ground-station bridge, signing and the autopilot backend."""

from __future__ import annotations

from dataclasses import dataclass, field

from wire.addresses import parse_clock, parse_udp
from wire.link import LinkConfig
from wire.signing import check_exposure, check_session_nonce, is_loopback_host, load_key, session_key
from world_model.checks import check_number
from world_model.scenario import ScenarioRef

from .arducopter import ArduCopterConfig
from .world import WorldConfig


@dataclass(frozen=True)
class WorldProcessConfig:
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Zenoh session and keys."""
    clock: str = "lockstep"
    """lockstep, realtime or x<k>."""
    lockstep_timeout_s: float = 5.0
    """Lockstep: wall seconds to wait for missing targets before running the slot anyway (a ground
    start on two busy cores needs seconds for the first slots)."""
    replan_wait_s: float = 180.0
    """Lockstep: wall seconds a slot waits instead for a vehicle whose runtime says it is re-planning
    the fleet after a loss (its status; the runtime gives up after its own replan_timeout_s)."""
    duration_s: float = 0.0
    """Stop after this much simulated time (0 = at the episode end)."""
    airborne: bool = False
    """Start every vehicle armed in GUIDED at the mission altitude (the batched env's t = 0)."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Sub-steps, noise and autopilot settings."""
    drop_rate: float = 0.0
    """Fraction of outgoing vehicle frames dropped."""
    latency_s: float = 0.0
    """Extra wall-clock delay of outgoing vehicle frames."""
    jitter_s: float = 0.0
    """Uniform jitter added to that delay."""
    tlog: str = ""
    """Path of the telemetry log ('' = none): every frame that parsed, in and out."""
    metrics_log: str = ""
    """Path of the metrics recording ('' = none): a header line (the area, LBDs and fleet size),
    then each slot's metrics document as published, one JSON line each (`lbdsil view` replays it)."""
    rejected_log: str = ""
    """Where input that did not parse is logged, one line per sample, at most 4 MB ('' = rejected.log
    next to the tlog; none without a tlog)."""
    gcs: str = ""
    """Ground-station bridge 'udpout:HOST:PORT': all vehicle traffic is sent there as MAVLink over UDP,
    and what comes back is handed to the vehicles ('' = none)."""
    wait_for: tuple[int, ...] = field(default=(), metadata={"metavar": "SYSIDS"})
    """System ids of policy runtimes to wait for (their status key) before the first slot, so
    that none of them misses the start; the launcher passes every UAV. In lockstep, t = 0 also waits
    (up to lockstep_timeout_s) until each of their vehicles on the ground has its takeoff under way."""
    start_timeout_s: float = 90.0
    """Give up waiting for `wait_for` after this many wall seconds and start anyway (runtimes that plan
    at start take tens of seconds on a loaded machine)."""
    summary: str = ""
    """Write the summary (with the trajectory) as JSON to this path at the end ('' = none)."""
    mavlink_key: str = ""
    """MAVLink2 signing key file (32 raw bytes or 64 hex digits, mode 0600): every frame the world
    sends is signed, and the vehicles accept only frames signed with it ('' = no signing)."""
    session_nonce: str = ""
    """32 hex digits given by the launcher: the session's signing key is derived from the key file
    and this nonce (`wire.signing.session_key`), so frames of another session never verify ('' = the
    key file's key as it is, for processes started by hand)."""
    insecure: bool = False
    """Allow unsigned MAVLink (no --mavlink-key) on a non-loopback endpoint (still warned about)."""
    gcs_accept_any: bool = False
    """GCS bridge: hand on datagrams from any sender, not only from the --gcs HOST:PORT."""
    gcs_key: str = ""
    """GCS bridge: key file of the GCS (MAVProxy: SHA-256 of its signing passphrase). Only GCS
    frames signed with it reach the vehicles, and what the bridge sends the GCS is signed with it
    ('' = GCS frames are checked like any other, with --mavlink-key if given)."""
    gcs_beacons: bool = False
    """GCS bridge: send the ground station the lbdsil messages too (LBDSIL_SENSOR_BEACON, most of the
    vehicles' traffic, and the charging and energy reports: ids no ground station knows; a runtime
    flying over `--mavlink udpin:` through the bridge needs them; the Zenoh runtimes always get them)."""
    gcs_unsigned: bool = False
    """GCS bridge: in a signed session, hand the vehicles the ground station's unsigned frames as
    trusted (a local MAVSDK or QGroundControl cannot sign). Only for a GCS on loopback, refused for
    any other address, and counted in the summary (`gcs.unsigned_trusted`)."""
    vehicles: ArduCopterConfig = field(default_factory=ArduCopterConfig)
    """What flies the UAVs: the emulated autopilot or real ArduCopter SITL processes (sil/arducopter.py)."""
    sitl_dir: str = ""
    """ArduCopter: where each SITL's scratch directory (eeprom, logs, its output) goes ('' = sitl/ next to
    the summary or tlog, else a temporary directory)."""

    def signing_key(self) -> bytes | None:
        """The session's MAVLink signing key (None: no signing)."""
        return session_key(load_key(self.mavlink_key), self.session_nonce) if self.mavlink_key else None

    def validate(self) -> WorldProcessConfig:
        parse_clock(self.clock)
        self.vehicles.validate()
        if self.vehicles.arducopter and parse_clock(self.clock) == 0.0:
            raise ValueError(
                "clock lockstep is not available with --autopilot arducopter: ArduPilot's physics keeps "
                "its own time (use --clock realtime or x<k>)"
            )
        if self.vehicles.arducopter and self.airborne:
            raise ValueError(
                "airborne is not available with --autopilot arducopter: a real ArduCopter starts on the "
                "ground (its runtime arms it and takes off)"
            )
        self.scenario.validate()
        dynamics = self.scenario.load().dynamics.model
        if self.vehicles.arducopter and dynamics != "kinematic":
            raise ValueError(
                f"dynamics.model = {dynamics!r} models the emulated autopilot: with --autopilot "
                "arducopter, ArduCopter's own physics flies the vehicles"
            )
        self.link.validate()
        check_exposure(self.link.listen + self.link.connect, self.mavlink_key, self.insecure)
        if self.mavlink_key:
            load_key(self.mavlink_key)  # a missing, open or malformed key fails here, not mid-run
        check_session_nonce(self.session_nonce)
        self.world.validate()
        if self.gcs:
            parse_udp(self.gcs, "gcs", "udpout")
        if self.gcs_key:
            if not self.gcs:
                raise ValueError("gcs_key needs a GCS bridge (--gcs udpout:HOST:PORT)")
            load_key(self.gcs_key)
        if self.gcs_unsigned:
            if not self.gcs or self.gcs_key:
                raise ValueError("gcs_unsigned needs a GCS bridge (--gcs udpout:HOST:PORT) and no --gcs-key")
            if not is_loopback_host(parse_udp(self.gcs, "gcs", "udpout")[0]) or self.gcs_accept_any:
                raise ValueError(
                    f"gcs_unsigned: the GCS {self.gcs} is not on loopback (or --gcs-accept-any is "
                    "given): unsigned commands are trusted only from this host's own ground station"
                )
        check_number("start_timeout_s", self.start_timeout_s, 0, low_open=True)
        check_number("lockstep_timeout_s", self.lockstep_timeout_s, 0, low_open=True)
        check_number("replan_wait_s", self.replan_wait_s, 0, low_open=True)
        check_number("duration_s", self.duration_s, 0)
        check_number("drop_rate", self.drop_rate, 0, 1)
        if self.drop_rate == 1:
            raise ValueError("drop_rate = 1: must be < 1 (every frame lost)")
        check_number("latency_s", self.latency_s, 0)
        check_number("jitter_s", self.jitter_s, 0)
        return self
