"""Whole SIL sessions by fleet size: the world and one runtime process per UAV on this machine.

`lbdsil bench session --uavs 4,16,64 --json` flies one accelerated session (`lbdsil launch`, clock
x5 by default) per fleet size on the paper's scenario with the fleet replaced by n UAVs on a grid
near the LBD site, the laser's beam count scaled with the fleet (the paper's 10 beams for 4 UAVs,
2.5 per UAV) so that the physics can keep every UAV charged. It reports what grows with the
fleet: the real-time factor the world kept, each runtime's peak RSS, the frames each runtime parsed
per slot (its own stream plus its teammates' `mav/fleet` state: O(fleet) small frames, not
O(fleet) whole streams; `--teammates telemetry` shows the other way), the decision latency and
whether every runtime lasted the session.

`--autopilot arducopter` flies each UAV on a real ArduCopter SITL (from the ground: ArduPilot's
vehicles start landed); each row then also gives the slowest SITL's own pace (`sitl_time_factor_min`:
ArduPilot's simulated seconds per wall second), which the session's clock follows.

Policy "auto": the shipped fleet policy where its manifest's ranges cover the fleet, else its tour
teacher (`heuristic:tour-targets`, the same driver and rules for any fleet size); each row says
which one flew.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import replace
from pathlib import Path

from fleet_brain.teacher import TEACHER_POLICY
from policy_runtime.fleet_artifact import load_fleet_artifact
from sil.arducopter import ArduCopterConfig
from sil.autopilot import AutopilotConfig
from sil.launch import SESSION_RUNTIME, SESSION_WORLD, LaunchConfig, run_launch
from sil.world import WorldConfig
from world_model.scenario import ScenarioRef

from .world import grid_start_positions

FLEET_POLICY = "policies/fleet_mappo_tm.lbdpolicy"
BEAMS_PER_UAV = 2.5


def fleet_scenario(scenario: ScenarioRef, n: int, slots: int) -> ScenarioRef:
    return ScenarioRef(
        scenario.path,
        scenario.overrides
        + (
            f"uav.count={n}",
            grid_start_positions(n),
            f"laser.count={max(10, math.ceil(BEAMS_PER_UAV * n))}",
            f"time.episode_slots={slots}",
        ),
    )


def pick_policy(policy: str, scenario: ScenarioRef) -> str:
    """'auto': the fleet policy if its ranges cover the scenario, else its tour teacher."""
    if policy != "auto":
        return policy
    try:
        load_fleet_artifact(FLEET_POLICY, scenario.load())
        return FLEET_POLICY
    except ValueError:  # outside the artifact's ranges
        return TEACHER_POLICY


def bench_session(
    scenario: ScenarioRef,
    uavs: list[int],
    policy: str = "auto",
    clock: str = "x5",
    slots: int = 300,
    teammates: str = "fleet",
    out: str = "",
    runtimes_per_process: int = 1,
    fleet_beacon_refresh_slots: int = 1,
    autopilot: str = "emulated",
    sitl_binary: str = "",
) -> dict:
    vehicles = ArduCopterConfig(autopilot=autopilot, sitl_binary=sitl_binary).validate()
    results = []
    root = Path(out) if out else Path(tempfile.mkdtemp(prefix="lbdsil-bench-session-"))
    for n in uavs:
        sc_ref = fleet_scenario(scenario, n, slots)
        flown = pick_policy(policy, sc_ref)
        cfg = LaunchConfig(
            scenario=sc_ref,
            policy=flown,
            clock=clock,
            world=replace(
                SESSION_WORLD,
                airborne=not vehicles.arducopter,
                world=WorldConfig(
                    autopilot=AutopilotConfig() if vehicles.arducopter else AutopilotConfig(failsafe_fraction=0.0),
                    fleet_beacon_refresh_slots=fleet_beacon_refresh_slots,
                ),
                vehicles=vehicles,
                start_timeout_s=max(90.0, 6.0 * n),
            ),
            runtime=replace(SESSION_RUNTIME, teammates=teammates),
            status_every_s=0.0,
            out=str(root / f"uavs{n}"),
            runtimes_per_process=runtimes_per_process,
        )
        summary = run_launch(cfg)
        rts = [r for r in summary["runtimes"].values() if r]
        slots_flown = max(int(summary.get("slots") or 0), 1)
        # lost: a runtime that failed, or whose last decision came before the session's end (a runtime
        # leaving as the episode ends is not lost)
        exits = summary.get("exit_codes") or {}
        groups = summary.get("runtime_processes") or {}
        lost = {str(k) for name, code in exits.items() if code not in (0, None) for k in groups.get(name, ())}
        lost |= {str(k) for k, r in summary["runtimes"].items() if not r or int(r.get("slot", -1)) < slots_flown - 2}
        results.append(
            {
                "uavs": n,
                "policy": flown,
                "clock": clock,
                "teammates": teammates,
                "slots": summary.get("slots"),
                "real_time_factor": summary.get("real_time_factor"),
                # a process's peak RSS shared out over the runtimes it ran
                "runtime_rss_mb": max(
                    (round(r.get("peak_rss_mb", 0.0) / r.get("runtimes_in_process", 1), 1) for r in rts), default=None
                ),
                "process_rss_mb": max((r.get("peak_rss_mb", 0.0) for r in rts), default=None),
                "runtimes_per_process": runtimes_per_process,
                "fleet_beacon_refresh_slots": fleet_beacon_refresh_slots,
                "frames_per_runtime_per_slot": round(sum(r["frames_in"] for r in rts) / max(len(rts), 1) / slots_flown, 1),
                "decision_p99_us": max((r["decision_latency_us"]["p99"] for r in rts), default=None),
                "runtimes_reporting": len(rts),
                "runtimes_lost": len(lost),
                "world_frames_per_slot": round((summary["messages"]["sent"] or 0) / slots_flown, 1),
                "autopilot": autopilot,
                "sitl_time_factor_min": min((v["sitl_time_factor"] for v in summary["arducopter"]["vehicles"]), default=None)
                if "arducopter" in summary
                else None,
                "peak_aoi_s": summary.get("peak_aoi_s"),
                "dead_uavs": summary.get("dead_uavs"),
                "collisions": summary.get("collisions"),
                "out": cfg.out,
            }
        )
    return {"results": results}
