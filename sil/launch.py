"""`lbdsil launch`: one SIL session = the world process and one runtime process per UAV.

The launcher spawns every process before it opens its own Zenoh session (never fork after a
session is open), runtimes first: they connect to the world's endpoint and keep retrying, and the
world waits (`--wait-for`) until each has announced itself, so nobody misses the start. It then
shows a status view from the session's metrics and runtime-status keys, and at the end (episode
over, Ctrl-C or SIGTERM) stops the processes in order (world, then runtimes: SIGTERM, then
SIGKILL after a grace period) and writes `summary.json`, `trajectories.png`, the .tlog and one
decision log per UAV into the output directory.

`LaunchConfig` holds the launcher's own settings and templates of its children's configs (the world,
the runtimes and the Zenoh link they share): their fields are `launch` flags, but for what the
launcher sets per child (`WORLD_SET_BY_LAUNCHER`, `RUNTIME_SET_BY_LAUNCHER`, `LINK_SET_BY_LAUNCHER`).
"""

from __future__ import annotations

import functools
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from fleet_brain.teacher import TEACHER_POLICY
from policy_runtime.artifact import load_artifact
from policy_runtime.fleet_artifact import load_fleet_artifact, tour_settings
from policy_runtime.planner import PLANNERS
from policy_runtime.process import RuntimeProcessConfig
from policy_runtime.runtime import RuntimeConfig
from policy_runtime.spec import PolicySpec
from wire.addresses import check_port, parse_clock
from wire.ardupilot import MAX_COMPANION_VEHICLES
from wire.link import LinkConfig, free_tcp_port
from wire.signing import SESSION_NONCE_BYTES, create_key_file, load_key, session_key
from world_model.checks import check_number
from world_model.motion import guided_lead_m
from world_model.scenario import ScenarioRef, to_plain_dict

from .children import Proc, stop_children
from .recordings import write_json_atomic
from .session_dir import archive_previous_session, output_dir, summarise
from .session_watch import Watch, watch_session
from .view import DEFAULT_ADDRESS as DEFAULT_VIEW_ADDRESS
from .view import RECORDING as METRICS_RECORDING
from .view import RecordingTail, ViewServer, ViewState, view_layout
from .view import parse_address as parse_view_address
from .world_process import WorldProcessConfig

SESSION_PLANNERS = (*PLANNERS, TEACHER_POLICY)
"""The non-learned policies a session flies: the cycle planner and the fleet policy's tour teacher."""


SESSION_WORLD = WorldProcessConfig()
"""The template of a session's world: a world's own defaults (a test holds that the launcher's flags
start from them)."""

SESSION_RUNTIME = RuntimeProcessConfig(policy="", sysid=1)
"""The template of a session's runtimes: a runtime's defaults (its policy and system id are the
launcher's)."""

SESSION_LINK = LinkConfig()
"""The Zenoh side every process of a session shares (its defaults: session "sil")."""

WORLD_SET_BY_LAUNCHER = {
    "scenario": "scenario",
    "link": "link, port and router (the world listens, or is the router's client)",
    "clock": "clock",
    "latency_s": "sim_latency_s in wall seconds",
    "jitter_s": "sim_jitter_s in wall seconds",
    "tlog": "<out>/session.tlog",
    "metrics_log": "<out>/metrics.jsonl",
    "rejected_log": "'': <out>/rejected.log, next to the tlog",
    "summary": "<out>/world.json",
    "sitl_dir": "'': <out>/sitl, next to the summary",
    "wait_for": "every UAV",
    "mavlink_key": "mavlink_key, or <out>/session.key",
    "session_nonce": "a new one per session",
    "insecure": "False: every session is signed",
}
"""What the launcher sets in its world (no flag): template field -> what it is set from."""

RUNTIME_SET_BY_LAUNCHER = {
    "policy": "policy",
    "sysid": "the vehicle",
    "sysids": "runtimes_per_process",
    "link": "link, port and router",
    "mavlink": "'': a session's runtimes talk over Zenoh",
    "scenario": "scenario",
    "allow_scenario_change": "scenario (its overrides)",
    "runtime.estimator.fix_sigma_m": "world.world.gps_noise_m",
    "runtime.estimator.battery_sigma_j": "world.world.gps_noise_m (0 without noise)",
    "runtime.waypoints": "waypoints",
    "runtime.target_lead_m": "world.vehicles and the scenario",
    "log": "<out>/runtime-{sysid}.jsonl",
    "keep_running": "False: a session ends with its episode",
    "mavlink_key": "mavlink_key, or <out>/session.key",
    "session_nonce": "a new one per session",
    "insecure": "False: every session is signed",
    "plan": "<out>/plan.json (planned once by the launcher)",
}
"""What the launcher sets in every runtime (no flag). It also raises `resume_fraction` above the
failsafe and `orphan_timeout_s` by the SITLs' boot time (`runtime_config`)."""

LINK_SET_BY_LAUNCHER = {
    "mode": "router (peer, or client of the router)",
    "listen": "port (the world's listener)",
    "connect": "port or router",
}
"""What the launcher sets in each process's link (no flag)."""


@dataclass(frozen=True)
class LaunchConfig:
    scenario: ScenarioRef = field(default_factory=ScenarioRef)
    """The scenario: TOML file and overrides (with overrides a paper policy flies it with
    allow_scenario_change)."""
    policy: str = "policies/fleet_mappo_tm.lbdpolicy"
    """The .lbdpolicy every runtime flies, or heuristic:cycle / heuristic:tour-targets (the fleet
    policy's tour teacher: any fleet size; its tour is planned once, as a fleet policy's)."""
    clock: str = "x20"
    """lockstep, realtime or x<k>."""
    sim_latency_s: float = 0.0
    """Extra delay of vehicle frames in simulated seconds (the world's `latency_s` is wall seconds: this
    divided by k for a clock x<k>; in lockstep, which has no wall pace, taken as wall seconds)."""
    sim_jitter_s: float = 0.0
    """Uniform jitter on that delay, simulated seconds (likewise)."""
    waypoints: str = field(default="auto", metadata={"choices": ("auto", "slot", "target"), "metavar": "{auto,slot,target}"})
    """Fleet policies: "slot" (the move rule's waypoint each slot, what lockstep parity needs),
    "target" (the target as one guided waypoint: a lost frame costs nothing, the autopilot keeps
    flying there) or "auto" (slot in lockstep, target on a free-running clock)."""
    mavlink_key: str = field(default="", metadata={"metavar": "FILE"})
    """MAVLink2 signing key file for the session (32 raw bytes or 64 hex digits, mode 0600); '' =
    a new random key per session, written to <out>/session.key (mode 0600). The world and every
    runtime sign what they send and accept only signed frames."""
    out: str = "runs/sil"
    """Output directory: one session's files; an earlier session's are moved to previous/<start time>/."""
    port: int = 0
    """TCP port of the world's endpoint on 127.0.0.1 (0 = a free one)."""
    router: str = field(default="", metadata={"metavar": "ENDPOINT"})
    """A Zenoh router's endpoint (`lbdsil router`, e.g. with deploy/zenoh/router-acl.json5) where
    every process of the session meets instead of at the world's own listener: the world, the
    runtimes and the launcher's view all connect to it as clients ('' = the world listens on `port`)."""
    status_every_s: float = 1.0
    """Status view refresh (0 = no view)."""
    view: str = field(default="", metadata={"metavar": "HOST:PORT", "const": DEFAULT_VIEW_ADDRESS})
    """Serve the live session view (a web page: the area, LBDs, sensors by age, the fleet, the AoI
    plot; sil/view.py) on this address; `--view` alone serves it on 127.0.0.1:8765 ('' = none)."""
    grace_s: float = 10.0
    """Wall seconds a process gets to exit after SIGTERM before SIGKILL."""
    runtimes_per_process: int = 1
    """Runtimes one process runs (`lbdsil runtime --sysids`): dense fleets on few cores. Each is
    still an independent runtime with its own vehicle keys, signed stream and replica of the fleet;
    the runtimes of a process share its Zenoh session and one parse of the teammates' state."""
    link: LinkConfig = field(default_factory=lambda: SESSION_LINK, metadata={"parent_sets": tuple(LINK_SET_BY_LAUNCHER)})
    """The Zenoh side of every process of the session and the launcher's own view (SESSION_LINK);
    "{role}" in its zenoh_config_file becomes world, uav<k> or observer (per-role certificates). The
    session endpoint, peer mode and scouting off are applied on top (leave endpoints out of the
    file). Per-role access control is enforced by a router: deploy/README.md, section 5."""
    world: WorldProcessConfig = field(
        default_factory=lambda: SESSION_WORLD, metadata={"parent_sets": tuple(WORLD_SET_BY_LAUNCHER)}
    )
    """The world process (SESSION_WORLD, flags of its own; what the launcher sets:
    WORLD_SET_BY_LAUNCHER). Its GPS noise is told to every runtime's filter."""
    runtime: RuntimeProcessConfig = field(
        default_factory=lambda: SESSION_RUNTIME,
        metadata={"parent_sets": tuple(RUNTIME_SET_BY_LAUNCHER), "flags": {"runtime.seed": "--runtime-seed"}},
    )
    """Every runtime process (SESSION_RUNTIME; what the launcher sets: RUNTIME_SET_BY_LAUNCHER)."""

    def validate(self) -> LaunchConfig:
        parse_clock(self.clock)
        check_port(self.port)
        self._check_templates()
        if self.router:
            if self.port:
                raise ValueError(
                    f"port = {self.port} and router = {self.router!r}: with a router the world listens nowhere; give one of them"
                )
            LinkConfig(connect=(self.router,)).validate()
        self.scenario.validate()
        w = self.world
        mission = self.scenario.load()
        if w.vehicles.arducopter and mission.dynamics.model != "kinematic":
            raise ValueError(
                f"dynamics.model = {mission.dynamics.model!r} models the emulated autopilot: with "
                "--autopilot arducopter, ArduCopter's own physics flies the vehicles"
            )
        count = mission.uav.count
        if count > MAX_COMPANION_VEHICLES:
            raise ValueError(
                f"uav.count = {count}: a session runs one runtime per UAV, at most "
                f"{MAX_COMPANION_VEHICLES} (each runtime's system id is 190 + the vehicle's)"
            )
        if w.airborne and mission.uav.takeoff_slots:
            raise ValueError(
                f"uav.takeoff_slots = {mission.uav.takeoff_slots} with airborne: an airborne launch "
                "flies from t = 0 (takeoff_slots models a start from the ground)"
            )
        self._check_policy(mission)
        wait_s, timeout_s = w.replan_wait_s, self.runtime.runtime.replan_timeout_s
        if self.clock == "lockstep" and wait_s < timeout_s:
            raise ValueError(
                f"replan_wait_s = {wait_s:g}: below the runtimes' replan_timeout_s = {timeout_s:g}; a lockstep "
                "slot would run on while its runtimes still wait for their re-plan (give the world the longer wait)"
            )
        for name, value in (
            ("gps_noise_m", w.world.gps_noise_m),
            ("sim_latency_s", self.sim_latency_s),
            ("sim_jitter_s", self.sim_jitter_s),
            ("duration_s", w.duration_s),
        ):
            check_number(name, value, 0)
        check_number("grace_s", self.grace_s, 0, low_open=True)
        check_number("status_every_s", self.status_every_s, 0)
        if self.mavlink_key:
            load_key(self.mavlink_key)
        if self.view:
            parse_view_address(self.view)
        if not 1 <= self.runtimes_per_process <= MAX_COMPANION_VEHICLES:
            raise ValueError(f"runtimes_per_process = {self.runtimes_per_process}: must lie in [1, {MAX_COMPANION_VEHICLES}]")
        if self.runtimes_per_process > 1 and "{role}" in self.link.zenoh_config_file:
            raise ValueError(
                f"runtimes_per_process = {self.runtimes_per_process}: per-role Zenoh configs "
                f"({self.link.zenoh_config_file}) give each UAV's runtime a process of its own"
            )
        if self.link.zenoh_config_file:
            for role in ("world", "observer", *(f"uav{k}" for k in range(1, count + 1))):
                _link(self, "tcp/127.0.0.1:0", role, listen=role == "world").validate()
        # the children's own rules, before anything starts (the session's key is made at its start,
        # so none is needed here)
        endpoint, out = self.router or "tcp/127.0.0.1:0", Path(self.out)
        replace(_world(self, endpoint, count, out), insecure=True).validate()
        replace(_runtime(self, endpoint, 1, out), insecure=True).validate()
        return self

    def _check_templates(self) -> None:
        """A value the launcher sets itself, given in a --config file, would be lost: refused."""
        for name, template, base, sets in (
            ("link", self.link, SESSION_LINK, LINK_SET_BY_LAUNCHER),
            ("world", self.world, SESSION_WORLD, WORLD_SET_BY_LAUNCHER),
            ("runtime", self.runtime, SESSION_RUNTIME, RUNTIME_SET_BY_LAUNCHER),
        ):
            for path, source in sets.items():
                if _get(template, path) != _get(base, path):
                    raise ValueError(f"{name}.{path} = {_get(template, path)!r}: the launcher sets it ({source})")

    @functools.cached_property
    def spec(self) -> PolicySpec:
        """`policy` parsed once (policy_runtime.spec): the kind of policy the session flies."""
        return PolicySpec.parse(self.policy)

    def _check_policy(self, mission) -> None:
        spec = self.spec
        trusted = self.runtime.trusted_key or None
        if spec.is_heuristic:
            if self.policy not in SESSION_PLANNERS:
                raise ValueError(f"policy {self.policy!r}: a session can fly {', '.join(SESSION_PLANNERS)} or a .lbdpolicy file")
            if trusted:
                raise ValueError(f"trusted_key = {trusted!r}: a {self.policy} session has no artifact to verify")
        elif not Path(self.policy).is_file():
            raise ValueError(f"policy artifact not found: {self.policy}")
        elif spec.is_fleet:  # verified here (member digests, and that it fits the mission), not first in every runtime
            load_fleet_artifact(self.policy, mission, trusted_key=trusted)
        else:
            load_artifact(self.policy, mission, allow_scenario_change=bool(self.scenario.overrides), trusted_key=trusted)


def _get(cfg, dotted: str):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _link(cfg: LaunchConfig, endpoint: str, role: str, listen: bool = False) -> LinkConfig:
    """The Zenoh side of one process of the session: the world listens, everyone else connects."""
    file = cfg.link.zenoh_config_file.replace("{role}", role)
    if cfg.router:  # everyone, the world too, is the router's client (it forwards to clients, not peers)
        return replace(cfg.link, mode="client", connect=(cfg.router,), zenoh_config_file=file)
    return replace(
        cfg.link,
        mode="peer",
        listen=(endpoint,) if listen else (),
        connect=() if listen else (endpoint,),
        zenoh_config_file=file,
    )


def _cli() -> list[str]:
    return [sys.executable, "-m", "lbdsil.cli"]


def world_config(cfg: LaunchConfig, endpoint: str, n_uav: int, out: Path, key: str = "") -> WorldProcessConfig:
    """The world process of the session, as the config file it is started with."""
    return _world(cfg, endpoint, n_uav, out, key).validate()


def _world(cfg: LaunchConfig, endpoint: str, n_uav: int, out: Path, key: str = "") -> WorldProcessConfig:
    factor = parse_clock(cfg.clock) or 1.0  # lockstep: take latency and jitter as wall seconds
    return replace(
        cfg.world,
        scenario=cfg.scenario,
        link=_link(cfg, endpoint, "world", listen=True),
        clock=cfg.clock,
        latency_s=cfg.sim_latency_s / factor,
        jitter_s=cfg.sim_jitter_s / factor,
        tlog=str(out / "session.tlog"),
        metrics_log=str(out / METRICS_RECORDING),
        wait_for=tuple(range(1, n_uav + 1)),
        summary=str(out / "world.json"),
        mavlink_key=key,
    )


def _waypoints(cfg: LaunchConfig) -> str:
    if cfg.waypoints != "auto":
        return cfg.waypoints
    return "slot" if parse_clock(cfg.clock) == 0.0 else "target"  # 0.0: lockstep


def runtime_groups(cfg: LaunchConfig, n_uav: int) -> list[tuple[int, ...]]:
    """The system ids each runtime process flies: runs of `runtimes_per_process`."""
    k = cfg.runtimes_per_process
    return [tuple(range(a, min(a + k, n_uav + 1))) for a in range(1, n_uav + 1, k)]


def process_name(sysids: tuple[int, ...]) -> str:
    return f"runtime-{sysids[0]}" if len(sysids) == 1 else f"runtimes-{sysids[0]}-{sysids[-1]}"


def runtime_settings(cfg: LaunchConfig) -> RuntimeConfig:
    """What every runtime of the session runs with: its estimator for the session's GPS noise, its
    waypoints for the clock and its target lead for the autopilot."""
    noise_m = cfg.world.world.gps_noise_m
    rt = cfg.runtime.runtime
    estimator = replace(rt.estimator, fix_sigma_m=noise_m, battery_sigma_j=300.0 if noise_m > 0 else 0.0)
    waypoints, sc = _waypoints(cfg), cfg.scenario.load()
    lead_m = 0.0
    if waypoints == "target":  # a vehicle that brakes at each target is sent past it
        lead_m = cfg.world.vehicles.guided_lead_m(sc.uav.speed_mps, sc.time.slot_s)
        if sc.dynamics.model == "arducopter":
            lead_m = guided_lead_m(sc.uav.speed_mps, sc.time.slot_s, sc.dynamics.accel_mps2)
    return replace(rt, estimator=estimator, waypoints=waypoints, target_lead_m=lead_m)


def runtime_config(
    cfg: LaunchConfig, endpoint: str, sysids: int | tuple[int, ...], out: Path, key: str = "", plan: str = ""
) -> RuntimeProcessConfig:
    """The runtime process of the UAVs `sysids` (one, usually), as the config file it is started with."""
    return _runtime(cfg, endpoint, sysids, out, key, plan).validate()


def _runtime(
    cfg: LaunchConfig, endpoint: str, sysids: int | tuple[int, ...], out: Path, key: str = "", plan: str = ""
) -> RuntimeProcessConfig:
    group = (sysids,) if isinstance(sysids, int) else tuple(sysids)
    sysid = group[0]
    rc = replace(
        cfg.runtime,
        policy=cfg.policy,
        sysid=sysid,
        sysids=group if len(group) > 1 else (),
        link=_link(cfg, endpoint, f"uav{sysid}"),
        runtime=runtime_settings(cfg),
        log=str(out / "runtime-{sysid}.jsonl"),
        mavlink_key=key,
    )
    vehicles = cfg.world.vehicles
    if vehicles.arducopter:  # the world is silent while its SITLs boot and their EKFs settle
        rc = replace(rc, orphan_timeout_s=rc.orphan_timeout_s + vehicles.sitl_ready_timeout_s)
    # take GUIDED back only well above the failsafe threshold (no flapping)
    failsafe = cfg.world.world.autopilot.failsafe_fraction
    rc = replace(rc, resume_fraction=max(rc.resume_fraction, min(failsafe + 0.15, 0.95)))
    if cfg.policy in PLANNERS or flies_a_tour(cfg.spec):  # the mission's scenario, and its plan made once (`plan`)
        rc = replace(rc, scenario=cfg.scenario, plan=plan)
    elif cfg.scenario.overrides:
        rc = replace(rc, scenario=cfg.scenario, allow_scenario_change=True)
    if flies_a_tour(cfg.spec):  # a runtime restarted into the session (`runtime --config`) takes up a re-planned tour
        rc = replace(rc, state_file=str(out / "runtime-{sysid}.state.json"))
    return rc


def _started_with(command: str, cfg, path: Path) -> list[str]:
    """The command line of a child process: its config in a file, nothing assembled by hand."""
    path.write_text(json.dumps(to_plain_dict(cfg), indent=2))
    return _cli() + [command, "--config", str(path)]


def _session_key(cfg: LaunchConfig, out: Path) -> str:
    """The session's key file: the given one, or a fresh one of its own (signing is on in every session)."""
    if cfg.mavlink_key:
        return cfg.mavlink_key
    key = str((out / "session.key").resolve())
    create_key_file(key)
    return key


def _spawn(cfg: LaunchConfig, n_uav: int, out: Path, endpoint: str, key: str, nonce: str, plan: str):
    """Start the runtime processes, then the world: ({name: (sysids, Proc)}, the world's Proc)."""
    procs = {}
    for g in runtime_groups(cfg, n_uav):
        name = process_name(g)
        rc = replace(runtime_config(cfg, endpoint, g, out, key, plan), session_nonce=nonce)
        procs[name] = (g, Proc(name, _started_with("runtime", rc, out / f"{name}.config.json"), out))
    wc = replace(world_config(cfg, endpoint, n_uav, out, key), session_nonce=nonce)
    return procs, Proc("world", _started_with("world", wc, out / "world.config.json"), out)


def run_launch(cfg: LaunchConfig, stop: threading.Event | None = None, on_started=None) -> dict:
    """Run one session; returns the summary (also written to out/summary.json)."""
    cfg = planned_for_the_ground(cfg.validate())
    stop = stop or threading.Event()
    sc = cfg.scenario.load()
    out = output_dir(cfg.out)
    previous = archive_previous_session(out)
    plan = _plan(cfg, sc, out)
    endpoint = cfg.router or f"tcp/127.0.0.1:{cfg.port or free_tcp_port()}"
    key = _session_key(cfg, out)
    # the session's signing key is the key file's derived with a nonce of this session: frames of
    # another session with the same key file never verify in this one
    nonce = os.urandom(SESSION_NONCE_BYTES).hex()
    # bound before any child starts (an address in use fails the launch here); served from the loop on
    view = ViewServer(ViewState(view_layout(sc)), cfg.view) if cfg.view else None
    tail = RecordingTail(out / METRICS_RECORDING)
    started = time.monotonic()
    procs, world = _spawn(cfg, sc.uav.count, out, endpoint, key, nonce, plan)
    runtimes = {k: p for g, p in procs.values() for k in g}  # vehicle -> the process flying it
    pids = {"world": world.p.pid, "runtimes": {k: v.p.pid for k, v in runtimes.items()}, "endpoint": endpoint}
    if on_started:
        on_started(pids)
    (out / "pids.json").write_text(json.dumps(pids))
    watch = Watch()
    link = _link(cfg, endpoint, "observer")
    try:
        if view is not None:
            view.__enter__()
            print(f"view: {view.url}", flush=True)
        seal_key = session_key(load_key(key), nonce)
        watch = watch_session(cfg.status_every_s, link, seal_key, world, runtimes, started, view, tail, stop)
        world_rc = world.p.poll()
        if not watch.failure and world_rc not in (None, 0) and not stop.is_set():
            watch.failure = f"world exited with rc {world_rc}: {world.error()}"
    finally:
        exits = stop_children(cfg.grace_s, world, procs, ended=not watch.failure and not stop.is_set())
        if view is not None:
            for doc in tail.read():  # the last slots, written as the world ended
                view.state.push(doc)
            view.state.finish()
            view.close()
    if not watch.failure and not (out / "world.json").is_file():
        watch.failure = f"the world wrote no summary (exit code {exits['world']}): {world.error()}"
    if watch.failure:
        doc = {
            "error": watch.failure,
            "exit_codes": exits,
            "last_metrics": watch.metrics.encode() if watch.metrics else None,
            "previous_session": str(previous) if previous else None,
            "runtime_lost_at_wall_s": {str(k): round(v, 2) for k, v in watch.gone.items()},
            "wall_time_s": round(time.monotonic() - started, 2),
        }
        write_json_atomic(str(out / "error.json"), doc, indent=2)
        return doc
    return summarise(
        cfg,
        sc,
        out,
        exits,
        watch.gone,
        time.monotonic() - started,
        interrupted=stop.is_set(),
        processes={name: g for name, (g, _) in procs.items()},
        bad_metrics=watch.bad_metrics,
        previous=previous,
    )


def flies_a_tour(spec: PolicySpec) -> bool:
    """A fleet artifact or its tour teacher: the fleet flies one shared tour, planned once (`_plan`)."""
    return spec.text == TEACHER_POLICY or spec.is_fleet


def plans_its_start(spec: PolicySpec) -> bool:
    """A policy that plans the fleet's mission from its start (the tour, or the cycle planner's joins):
    a start later than planned, or skewed between vehicles, breaks the plan's timing."""
    return spec.text in PLANNERS or flies_a_tour(spec)


def planned_for_the_ground(cfg: LaunchConfig) -> LaunchConfig:
    """A launch from the ground whose policy plans the fleet's mission plans it for a start at the
    autopilot's takeoff (`ArduCopterConfig.takeoff_slots`), as `lbdsil evaluate --set
    uav.takeoff_slots=K` does: the tour and entries that are best from an airborne start are not from
    a late one (paper scenario, lockstep from the ground: 238 s planned airborne, 228 s planned for
    slot 36, as `evaluate --set uav.takeoff_slots=36`). The session's scenario gets the override, so
    the plan, the runtimes and summary.json agree on it; a `uav.takeoff_slots` given by the user stands."""
    sc = cfg.scenario.load()
    if cfg.world.airborne or sc.uav.takeoff_slots or not plans_its_start(cfg.spec):
        return cfg
    climb_mps = cfg.world.world.autopilot.climb_rate_mps
    k = cfg.world.vehicles.takeoff_slots(sc.uav.altitude_m, climb_mps, sc.time.slot_s)
    return replace(cfg, scenario=replace(cfg.scenario, overrides=(*cfg.scenario.overrides, f"uav.takeoff_slots={k}")))


def _plan(cfg: LaunchConfig, sc, out: Path) -> str:
    """A fleet policy's tour or the cycle planner's fleet plan, planned once here (numba; seconds)
    rather than in every runtime at its start: each runtime then flies it from `plan.json` without
    numba (fleet_brain.plan_file). Eight cycle runtimes planning at once on 2 cores missed the world's
    start gate (90 s)."""
    from fleet_brain.plan_file import write_cycle_plan, write_plan
    from planning.mission import SearchPlanner
    from policy_runtime.planner import planner_settings
    from world_model import WorldModel

    planner = SearchPlanner()

    path = str((out / "plan.json").resolve())
    if cfg.policy in PLANNERS:
        plan_cfg = planner_settings(runtime_settings(cfg))
        write_cycle_plan(path, sc, plan_cfg, planner.cycle_plan(sc, plan_cfg), policy=cfg.policy)
        return path
    settings = tour_settings(cfg.policy, sc, trusted_key=cfg.runtime.trusted_key or None)
    if settings is None:
        return ""
    targets, name = settings
    write_plan(path, sc, targets, planner.tour(WorldModel.from_scenario(sc), targets), policy=name)
    return path
