"""The settings of a policy-runtime process (`lbdsil runtime`): what it flies, over which link,
with which signing, for how long."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from fleet_brain.teacher import TEACHER_POLICY
from wire.addresses import parse_udp
from wire.ardupilot import COMPANION_SYSID_BASE, MAX_COMPANION_VEHICLES
from wire.link import LinkConfig
from wire.signing import check_exposure, check_session_nonce, load_key, session_key
from world_model import jit
from world_model.scenario import ScenarioRef

from .planner import PLANNERS
from .runtime import RuntimeConfig
from .spec import PolicySpec


@dataclass(frozen=True)
class RuntimeProcessConfig:
    policy: str
    """Path of the .lbdpolicy artifact, or a non-learned policy the runtime computes itself
    (heuristic:cycle, heuristic:tour-targets)."""
    sysid: int
    """MAVLink system id of the vehicle (UAV index + 1)."""
    sysids: tuple[int, ...] = ()
    """Fly several vehicles from this one process (`launch --runtimes-per-process`): their system
    ids, `sysid` first. Each is an independent runtime: its own vehicle keys, signed stream (its
    own system id and link id), replica of the fleet and decision log ('{sysid}' in `log` becomes
    its id); they share the process's Zenoh session and one parse of the teammates' frames
    (`TeammateFeed`). () = `sysid` alone."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Zenoh session and keys (unused with `mavlink`)."""
    mavlink: str = ""
    """'udpin:HOST:PORT': talk MAVLink over UDP (listen there, answer the sender) instead of Zenoh."""
    scenario: ScenarioRef = field(default_factory=lambda: ScenarioRef(path=""))
    """The scenario the vehicle flies: TOML file and overrides (no file = the artifact's own)."""
    allow_scenario_change: bool = False
    """Fly a scenario other than the artifact's (the observation layout must still match)."""
    trusted_key: str = field(default="", metadata={"metavar": "FILE"})
    """Ed25519 public key (PEM): fly the artifact only if it is signed by this key ('' = no
    signature needed)."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    """Estimator, stale-telemetry hold and backend."""
    log: str = ""
    """Decision log (JSON lines) path ('' = none); '{sysid}' in it becomes the vehicle's system id."""
    link_timeout_s: float = 3.0
    """No heartbeat from the vehicle for this long (wall time): link lost."""
    command_retry_s: float = 0.5
    """Resend an unanswered startup command after this long (wall time)."""
    resume_fraction: float = field(default=0.4, metadata={"flag": "--resume-battery"})
    """After a failsafe, ask for GUIDED again once the battery is above this fraction."""
    teammates: str = field(default="fleet", metadata={"choices": ("fleet", "telemetry"), "metavar": "{fleet,telemetry}"})
    """Where teammates' state comes from: "fleet" (their `mav/fleet` keys: the few frames the
    policy reads of each, so a runtime's input grows by ~4 frames per teammate and slot) or
    "telemetry" (every teammate's full stream, as a ground station sees it)."""
    teammate_wait_s: float = 0.25
    """Wall time to wait for the teammates' reports of a slot before deciding without them (in
    an accelerated session at most 30 % of the slot's wall duration)."""
    keep_running: bool = False
    """Stay up after the world's clock reaches the end of the episode (for restarts)."""
    max_wall_s: float = 0.0
    """Stop after this much wall time (0 = no limit)."""
    orphan_timeout_s: float = 60.0
    """Exit when nothing came from the world (telemetry or clock) for this many wall seconds: the
    session is gone (0 = wait forever; never with keep_running, which waits for the next episode)."""
    mavlink_key: str = ""
    """MAVLink2 signing key file (32 raw bytes or 64 hex digits, mode 0600): the runtime signs its
    commands and accepts only telemetry signed with it ('' = no signing)."""
    session_nonce: str = ""
    """32 hex digits given by the launcher: the session's signing key is derived from the key file
    and this nonce (`wire.signing.session_key`), so frames of another session never verify ('' = the
    key file's key as it is, for processes started by hand)."""
    insecure: bool = False
    """Allow unsigned MAVLink (no --mavlink-key) on a non-loopback endpoint (still warned about)."""
    plan: str = field(default="", metadata={"metavar": "FILE"})
    """Fleet policy or `heuristic:cycle`: the mission's tour or fleet plan, planned off the vehicle
    by `lbdsil plan` (refused unless it was planned for this scenario and the policy's target
    settings, or the planner settings this runtime's estimator and wind give); '' = plan it at
    start (seconds with numba)."""
    state_file: str = field(default="", metadata={"metavar": "FILE"})
    """Where a fleet runtime (fleet policy, tour teacher) keeps the tour its fleet re-planned to
    after a loss (`policy_runtime.tour_memory`), so that its process, restarted mid-mission, flies
    the tour its teammates fly and not the plan's ('' = kept in memory only; other policies keep
    nothing); '{sysid}' in it becomes the vehicle's system id."""
    jit: str = field(default="auto", metadata={"choices": ("auto", "python", "numba"), "metavar": "{auto,python,numba}"})
    """How the world model's loops run (world_model.jit): "python" (numba is never imported: about
    100 MB less memory, decisions up to a millisecond slower), "numba" (compiled, as in the
    simulator) or "auto" (python, unless the runtime plans at start: heuristic:cycle, or a fleet
    policy without `plan`)."""

    @functools.cached_property
    def spec(self) -> PolicySpec:
        """`policy` parsed once (policy_runtime.spec): the kind of policy it names."""
        return PolicySpec.parse(self.policy)

    def plans_at_start(self) -> bool:
        """Whether the runtime computes a plan before it flies (heuristic:cycle; a fleet policy without `plan`)."""
        if self.plan:
            return False
        return self.spec.is_heuristic or self.spec.is_fleet

    def jit_mode(self) -> str:
        """The mode `jit` selects: "auto" compiles only when the runtime plans at start (and numba is there)."""
        if self.jit != "auto":
            return self.jit
        return "numba" if self.plans_at_start() and jit.numba_installed() else "python"

    def endpoints(self) -> tuple[str, ...]:
        """Where the runtime's MAVLink travels: the UDP address, or the Zenoh endpoints."""
        return (self.mavlink,) if self.mavlink else self.link.endpoints()  # the --zenoh-config file's too

    def vehicles(self) -> tuple[int, ...]:
        """The system ids this process flies."""
        return self.sysids or (self.sysid,)

    def for_vehicle(self, sysid: int) -> RuntimeProcessConfig:
        """The config of the one runtime of vehicle `sysid` among `vehicles()`."""
        k = str(sysid)
        return replace(
            self, sysid=sysid, sysids=(), log=self.log.replace("{sysid}", k), state_file=self.state_file.replace("{sysid}", k)
        )

    def signing_key(self) -> bytes | None:
        """The session's MAVLink signing key (None: no signing)."""
        return session_key(load_key(self.mavlink_key), self.session_nonce) if self.mavlink_key else None

    def validate(self) -> RuntimeProcessConfig:
        for k in self.vehicles():
            if not 1 <= k <= MAX_COMPANION_VEHICLES:
                raise ValueError(
                    f"sysid = {k}: must lie in [1, {MAX_COMPANION_VEHICLES}] (the runtime's own "
                    f"system id is {COMPANION_SYSID_BASE} + sysid)"
                )
        if self.sysids:
            if self.sysids[0] != self.sysid:
                raise ValueError(f"sysids = {list(self.sysids)}: must start with sysid = {self.sysid}")
            if len(set(self.sysids)) != len(self.sysids):
                raise ValueError(f"sysids = {list(self.sysids)}: a vehicle is named twice")
            if len(self.sysids) > 1 and self.mavlink:
                raise ValueError(f"sysids = {list(self.sysids)}: a --mavlink UDP link flies one vehicle")
            if len(self.sysids) > 1 and self.log and "{sysid}" not in self.log:
                raise ValueError(f"log = {self.log!r}: with several sysids it needs '{{sysid}}' (one decision log per runtime)")
            if len(self.sysids) > 1 and self.state_file and "{sysid}" not in self.state_file:
                raise ValueError(f"state_file = {self.state_file!r}: with several sysids it needs '{{sysid}}' (one per runtime)")
        self.scenario.validate()
        if self.mavlink:
            parse_udp(self.mavlink, "mavlink", "udpin")
        else:
            self.link.validate()
        self.runtime.validate()
        for name in ("link_timeout_s", "command_retry_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} = {getattr(self, name)}: must be > 0")
        if not (math.isfinite(self.orphan_timeout_s) and self.orphan_timeout_s >= 0):
            raise ValueError(f"orphan_timeout_s = {self.orphan_timeout_s}: must be a finite number of seconds >= 0")
        if not 0 <= self.resume_fraction <= 1:
            raise ValueError(f"resume_fraction = {self.resume_fraction}: must lie in [0, 1]")
        check_exposure(self.endpoints(), self.mavlink_key, self.insecure)
        if self.mavlink_key:
            load_key(self.mavlink_key)  # a missing, open or malformed key fails here, not in flight
        check_session_nonce(self.session_nonce)
        if self.trusted_key:
            if self.spec.is_heuristic:
                raise ValueError(f"trusted_key = {self.trusted_key!r}: policy {self.policy} is no artifact to verify")
            from .artifact_signing import load_public_key

            load_public_key(self.trusted_key)
        if self.plan:
            if not (self.policy == TEACHER_POLICY or self.policy in PLANNERS or self.spec.is_fleet):
                raise ValueError(
                    f"plan = {self.plan!r}: only a fleet policy, {TEACHER_POLICY} or "
                    f"{', '.join(PLANNERS)} flies a plan file, not {self.policy}"
                )
            if not Path(self.plan).is_file():
                raise ValueError(f"plan = {self.plan!r}: file not found")
        if self.teammates not in ("fleet", "telemetry"):
            raise ValueError(f"teammates = {self.teammates!r}: choose fleet or telemetry")
        if self.jit not in ("auto", *jit.MODES):
            raise ValueError(f"jit = {self.jit!r}: choose auto, {' or '.join(jit.MODES)}")
        if self.jit == "numba" and not jit.numba_installed():
            raise ValueError("jit = 'numba': numba is not installed (pip install \"lbdsil[jit]\")")
        return self
