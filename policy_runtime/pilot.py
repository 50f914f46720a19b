"""The runtime's side of one vehicle: its telemetry, its startup and failsafe sequence and the
decisions of its runtime, one per slot, sent as guided position targets.

  wait for the heartbeat -> GUIDED, arm, take off to H (skipped if already flying in GUIDED)
  -> mission: every slot one SET_POSITION_TARGET_LOCAL_NED stamped with the slot
  -> the autopilot's failsafe (RTL/LAND) is followed, not fought; GUIDED is asked back once the
     battery is above `resume_fraction` and the vehicle is in the charging area
  -> link lost (no heartbeat) or a restarted world (time going back): forget, start over.

The sequence is the state machine of `policy_runtime.mission`, the decoding that of
`policy_runtime.telemetry`; the brain is the one `make_brain` makes of the policy argument.
"""

from __future__ import annotations

import json
import math
import resource
import time

import numpy as np

from fleet_brain.mission import MissionPlanner
from wire import dialect
from wire.addresses import parse_clock
from wire.ardupilot import COMPANION_SYSID_BASE, POSITION_ONLY_MASK
from wire.messages import MESSAGE_VERSION, ClockTick
from wire.signing import ReplayWindow, Verifier, keep_time, sign_outgoing
from world_model import jit

from .brains import make_brain
from .mission import Event, Mission, MissionConfig, Phase
from .process_config import RuntimeProcessConfig
from .runtime import Command, PolicyRuntime
from .telemetry import TeammateFeed, TelemetryDecoder, VehicleState

HEARTBEAT_PERIOD_MS = 1000
STREAM_REQUEST_S = 1.0
"""A direct link without own position for this long (wall s): ask the autopilot for its streams again."""
COUNTERS = (
    "frames_in",
    "frames_skipped",
    "bad_frames",
    "targets_sent",
    "commands_sent",
    "heartbeats_sent",
    "resets",
    "failsafes",
    "resumes",
    "operator_takeovers",
    "link_losses",
    "rejected_unsigned",
    "rejected_bad_signature",
    "rejected_replay",
    "rejected_foreign",
    "bad_clock",
)
"""A pilot's counters, in the order its status shows them (others are added as they occur)."""


def peak_rss_mb() -> float:
    """This process's peak resident set size (Linux VmHWM). Not getrusage's ru_maxrss: Linux keeps
    that across fork + exec, so a runtime started by a large launcher would report the launcher's
    size, not its own."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except (OSError, ValueError, IndexError):
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


def _plain(o):
    """A numpy scalar or array as its Python value (json's fallback): a field of a numpy type must not
    stop the decision log, let alone the runtime."""
    if hasattr(o, "tolist"):
        return o.tolist()
    return repr(o)


def decision_record(cmd: Command, now_s: float, battery_fraction: float, latency_us: float) -> str:
    """One line of the decision log (JSON): the command of a slot, and for fleet runtimes why and what
    the UAV decided."""
    row = {
        "slot": cmd.slot,
        "t_s": now_s,
        "kind": cmd.kind,
        "action": cmd.action,
        "reason": cmd.reason,
        "target_m": None if cmd.target_m is None else [round(float(v), 4) for v in cmd.target_m],
        "battery_fraction": None if math.isnan(battery_fraction) else round(battery_fraction, 4),
        "latency_us": round(latency_us, 1),
    }
    if cmd.decided:
        row["decided"] = cmd.decided
    if cmd.fleet_target is not None:
        row["fleet_target"] = cmd.fleet_target
    if cmd.rule_target is not None:
        row["rule_target"] = cmd.rule_target
    if cmd.mates_deciding:
        row["mates_deciding"] = [list(m) for m in cmd.mates_deciding]
    return json.dumps(row, default=_plain)


class Pilot:
    """The runtime's side of one vehicle: telemetry (`TelemetryDecoder`), the startup and failsafe
    sequence (`Mission`) and the decisions of the runtime brain, one per slot."""

    def __init__(
        self,
        cfg: RuntimeProcessConfig,
        transport,
        clock: str,
        feed: TeammateFeed | None = None,
        runtimes_in_process: int = 1,
        window: ReplayWindow | None = None,
        planner: MissionPlanner | None = None,
    ):
        """`transport`: what sends (`send(frame)`, `status(doc)`: a `VehicleChannel`); `feed`: the
        process's shared parse of the teammates' frames (its counters are shown in the status);
        `window`: the process's one replay window (a frame taken on one key is a replay on all), given
        to the feed's verifier too; a window of its own when None; `planner`: plans the mission
        at the start when `cfg.plan` names no plan file."""
        self.cfg, self.tx = cfg, transport
        self.feed, self.runtimes_in_process = feed, runtimes_in_process
        brain = make_brain(
            cfg.spec,
            cfg.scenario.load() if cfg.scenario.given else None,
            cfg.runtime,
            plan=cfg.plan,
            state_file=cfg.state_file,
            trusted_key=cfg.trusted_key or None,
            allow_scenario_change=cfg.allow_scenario_change,
            planner=planner,
        )
        self.rt = PolicyRuntime(brain, cfg.sysid - 1, cfg.runtime)
        self.sc = self.rt.scenario
        self.rt.warm_up()  # before we announce ourselves to the world's start gate
        self.m = dialect.load()
        # a system id of its own per companion (190 + the vehicle's), so a ground station tells them apart
        self.mav = self.m.MAVLink(
            None, srcSystem=COMPANION_SYSID_BASE + cfg.sysid, srcComponent=self.m.MAV_COMP_ID_ONBOARD_COMPUTER
        )
        verifier = self._signing(window)
        self.clock = clock  # "world": clock key ticks; "vehicle": own time_boot_ms
        self.log = open(cfg.log, "a", buffering=1) if cfg.log else None  # noqa: SIM115 (the runtime's life; close())
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.latency_us: list[float] = []
        self.U = self.sc.uav.count
        self.telemetry = TelemetryDecoder(
            self.m,
            cfg.sysid,
            self.U,
            self.sc.time.slot_s,
            self.sc.uav.capacity_j,
            self.rt,
            self,
            self.counters,
            verifier,
            own_only=bool(getattr(transport, "own_key_per_vehicle", False)),
        )
        self.mission = Mission(
            MissionConfig(
                self.sc.uav.altitude_m,
                link_timeout_s=cfg.link_timeout_s,
                command_retry_s=cfg.command_retry_s,
                resume_fraction=cfg.resume_fraction,
            )
        )
        self.ended = False
        self.orphaned = False  # the loop gave up on a world that went away
        self.wait_s = cfg.teammate_wait_s
        self._forget()

    def _signing(self, window: ReplayWindow | None) -> Verifier | None:
        """Sign what this runtime sends; the verifier of what it receives (None: no signing)."""
        if not self.cfg.mavlink_key:
            return None
        key = self.cfg.signing_key()
        if key is None:
            raise ValueError(f"mavlink_key = {self.cfg.mavlink_key!r}: no signing key in it")
        # link id = the vehicle's sysid: each runtime's signed stream is its own
        sign_outgoing(self.mav, key, link_id=self.cfg.sysid)
        return Verifier(key, window if window is not None else ReplayWindow())

    @property
    def phase(self) -> Phase:
        return self.mission.phase

    @property
    def v(self) -> VehicleState:
        return self.telemetry.state

    # --- state ----------------------------------------------------------------------------------
    def _forget(self) -> None:
        self.rt.reset()
        self.telemetry.forget()
        self.mission.reset()
        self.tick_slot = -1
        self.tick_wall = 0.0
        self.heartbeat_ms, self.heartbeat_wall = -1, -math.inf  # vehicle time and wall time of our last heartbeat
        self.fix_wall, self.streams_wall = -math.inf, -math.inf  # last own fix; last stream request (wall)

    def restart(self, why: str) -> None:
        self.counters["resets"] += 1
        self.note(f"reset: {why}")
        self._forget()

    def note(self, text: str) -> None:
        if self.log:
            self.log.write(json.dumps({"wall_s": round(time.time(), 3), "event": text}) + "\n")

    # --- inputs (TelemetryDecoder's listener) ---------------------------------------------------
    def handle_sample(self, data: bytes) -> list:
        """One sample of the vehicle's stream (teammates' frames in it count too); the frames accepted."""
        return self.telemetry.handle_sample(data)

    def on_heartbeat(self, first_after_loss: bool) -> None:
        if first_after_loss and self.mission.phase == Phase.LINK_LOST:
            self.restart("link back")
        self.mission.on_heartbeat()

    def on_own_fix(self, t_s: float) -> None:
        self.fix_wall = time.monotonic()
        if self.clock == "vehicle" and not self.v.energy_status:
            self.step()  # a real autopilot: no slot reports, decide on its own clock
            slot = int(math.floor(t_s / self.sc.time.slot_s + 1e-9))
            if slot > self.v.decided_slot:
                self.decide(slot, t_s)

    def on_ack(self, command: int) -> None:
        entry = self.m.enums["MAV_CMD"].get(command)
        if entry is not None:
            self.mission.on_ack(entry.name, self.v)

    def handle_tick(self, tick: object) -> None:
        """The world's clock: episode end and a fallback trigger if our report of the slot was lost.
        (Ticks and frames come through different subscriptions, so a tick may overtake the slot's
        frames: it never triggers a decision on its own straight away.)

        The clock is unsigned JSON, so a sample is believed only as far as the vehicle's own signed
        telemetry agrees: a slot must be an integer within the episode and at most one slot ahead of
        the vehicle's time; the episode ends only when the vehicle's time has reached it too; a clock
        that goes back is ignored (a restarted world shows in the vehicle's time, which restarts the
        runtime). Anything else is counted in `bad_clock`, never fatal."""
        T = self.sc.time.episode_slots
        try:
            decoded = ClockTick.decode(tick)
            factor = parse_clock(decoded.clock)
        except ValueError:  # MessageError too: not a clock tick, or a clock mode we do not know
            self.counters["bad_clock"] += 1
            return
        slot = decoded.slot
        if slot > T:
            self.counters["bad_clock"] += 1
            return
        own = self.telemetry.slot_of(self.v.last_time_ms) if self.v.last_time_ms >= 0 else -1
        if slot >= T:
            if own >= T - 1:
                if not self.ended:
                    self.rt.end_mission()
                self.ended = True
            else:
                self.counters["bad_clock"] += 1
            return
        if slot > own + 1 or slot + 1 < self.v.decided_slot:
            self.counters["bad_clock"] += 1
            return
        if slot > self.tick_slot:
            self.tick_slot, self.tick_wall = slot, time.monotonic()
        self.rt.clock_speed = factor
        self.wait_s = (
            self.cfg.teammate_wait_s if factor == 0 else min(self.cfg.teammate_wait_s, 0.3 * self.sc.time.slot_s / factor)
        )

    def poll(self) -> None:
        """Decide for the newest slot once its picture is complete (own report and every
        teammate's), or once waiting longer would eat into the slot."""
        v = self.v
        slot = max(v.boundary_slot, self.tick_slot)
        if slot <= v.decided_slot or slot >= self.sc.time.episode_slots:
            return
        self.step()  # the slot's report may complete the startup
        v = self.v
        if not self.mission.flying(v):
            return
        now = time.monotonic()
        if v.boundary_slot == slot:
            mates = v.mates_at.get(slot, set())
            complete = len(mates) >= self.U - 1
            if not complete and now - v.boundary_wall_s < self.wait_s:
                return
        elif now - self.tick_wall < self.wait_s:
            return  # the tick came first: give our report a moment
        self.decide(slot, slot * self.sc.time.slot_s)
        for k in [k for k in v.mates_at if k <= slot]:
            del v.mates_at[k]

    # --- outputs --------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        keep_time(self.mav)
        self.tx.send(msg.pack(self.mav))

    def _heartbeat(self, now: float) -> None:
        """A companion heartbeat once per second of the vehicle's time (or of wall time while the
        vehicle's time stands still): the autopilot's companion-loss failsafe watches for it."""
        t_ms = self.v.last_time_ms
        if self.v.last_heartbeat_s is None:
            return  # no vehicle yet: nobody to tell
        if (
            t_ms - self.heartbeat_ms >= HEARTBEAT_PERIOD_MS
            or t_ms < self.heartbeat_ms
            or now - self.heartbeat_wall >= HEARTBEAT_PERIOD_MS / 1000
        ):
            m = self.m
            self._send(
                m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3)
            )
            self.heartbeat_ms, self.heartbeat_wall = t_ms, now
            self.counters["heartbeats_sent"] += 1

    def _request_streams(self, now: float) -> None:
        """A real autopilot on a direct link streams only what it is asked for (ArduPilot: nothing on a
        port whose MAVn_* rates are 0): while the vehicle is heard but sends no position, ask for what
        the runtime reads (SET_MESSAGE_INTERVAL, once a second). A SIL world's streams need no asking."""
        if self.clock != "vehicle" or self.v.last_heartbeat_s is None or self.v.energy_status:
            return
        if now - self.fix_wall < STREAM_REQUEST_S or now - self.streams_wall < STREAM_REQUEST_S:
            return
        m = self.m
        for msgid, interval_us in (
            (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000),
            (m.MAVLINK_MSG_ID_BATTERY_STATUS, 1_000_000),
            (m.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 1_000_000),
        ):
            self._send(
                m.MAVLink_command_long_message(
                    self.cfg.sysid, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(msgid), float(interval_us), 0, 0, 0, 0, 0
                )
            )
        self.streams_wall = now
        self.counters["stream_requests"] = self.counters.get("stream_requests", 0) + 1

    def step(self) -> None:
        """Time-driven part: link supervision, our heartbeat, stream requests on a direct link, the
        startup / failsafe sequence."""
        now = time.monotonic()
        self._heartbeat(now)
        self._request_streams(now)
        cmd, event = self.mission.step(self.v, now)
        if event == Event.LINK_LOST:
            self.counters["link_losses"] += 1
            self.note("link lost")
            self._forget()
            self.mission.phase = Phase.LINK_LOST
            return
        if event == Event.MISSION:
            self.rt.reset_memory()
            self.note("mission")
        elif event == Event.FAILSAFE:
            self.counters["failsafes"] += 1
            self.note(f"autopilot took over (mode {self.v.mode}): following it")
        elif event == Event.RESUME:
            self.counters["resumes"] += 1
        elif event == Event.OPERATOR:
            self.counters["operator_takeovers"] += 1
            self.note(f"operator took the vehicle (mode {self.v.mode}): waiting for GUIDED")
        elif event == Event.HANDED_BACK:
            self.note("operator handed the vehicle back (GUIDED)")
        if cmd is not None:
            p = list(cmd.params) + [0.0] * (7 - len(cmd.params))
            self._send(self.m.MAVLink_command_long_message(self.cfg.sysid, 1, getattr(self.m, cmd.command), 0, *p))
            self.mission.sent(cmd, now)
            self.counters["commands_sent"] += 1

    def decide(self, slot: int, now_s: float) -> None:
        if not self.mission.flying(self.v) or slot <= self.v.decided_slot:
            return
        start = time.perf_counter_ns()
        if slot < self.sc.uav.takeoff_slots:
            # the mission's plan starts the fleet at that slot (a ground launch plans for its takeoff): a
            # vehicle at H sooner holds over its start until then, so the joins keep their planned timing
            here = np.array(self.sc.uav.start_positions_m[self.cfg.sysid - 1], dtype=np.float64)
            cmd = Command(slot, "hold", here, self.sc.uav.altitude_m, None, "takeoff")
        else:
            cmd = self.rt.decide(now_s, slot)
            if cmd.kind == "wait":  # (the brain re-plans: asked again at the next pass)
                return
        self.v.decided_slot = slot
        if cmd.target_m is not None:
            self._target(cmd)
        self.latency_us.append((time.perf_counter_ns() - start) / 1000.0)
        if self.log:
            self.log.write(decision_record(cmd, now_s, self.v.battery_fraction, self.latency_us[-1]) + "\n")

    def _target(self, cmd: Command) -> None:
        if cmd.target_m is None:
            return
        x_east, y_north = float(cmd.target_m[0]), float(cmd.target_m[1])
        stamp = int(round(cmd.slot * self.sc.time.slot_s * 1000))
        self._send(
            self.m.MAVLink_set_position_target_local_ned_message(
                stamp,
                self.cfg.sysid,
                1,
                self.m.MAV_FRAME_LOCAL_NED,
                POSITION_ONLY_MASK,
                y_north,
                x_east,
                -cmd.altitude_m,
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
        self.counters["targets_sent"] += 1

    def status(self) -> dict:
        lat = np.array(self.latency_us) if self.latency_us else np.zeros(1)
        bf = self.v.battery_fraction
        return {
            "v": MESSAGE_VERSION,  # wire.messages: the world reads a RuntimeReport out of it
            "sysid": self.cfg.sysid,
            "phase": self.phase.value,
            "signing": bool(self.cfg.mavlink_key),
            "orphaned": self.orphaned,
            "mode": self.v.mode,
            "slot": self.v.decided_slot,
            "replanning": self.rt.replanning,  # (wire.messages.RuntimeReport: a lockstep world waits longer)
            "battery_fraction": None if math.isnan(bf) else round(bf, 4),
            "decision_latency_us": {
                "p50": round(float(np.percentile(lat, 50)), 1),
                "p99": round(float(np.percentile(lat, 99)), 1),
                "samples": len(self.latency_us),
            },
            **self.counters,
            "inbox": self.tx.inbox_counters() if self.tx is not None else {},
            "runtime": self.rt.status(),
            "jit": jit.current_mode(),
            "numba_loaded": jit.numba_loaded(),
            "teammate_feed": dict(self.feed.counters) if self.feed is not None else None,
            # the process's peak, shared by the runtimes it runs
            "peak_rss_mb": peak_rss_mb(),
            "runtimes_in_process": self.runtimes_in_process,
        }

    def close(self) -> None:
        self.rt.close()
        if self.log:
            self.log.close()
