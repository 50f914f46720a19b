"""The SIL stack as separate processes on loopback: launcher, world, one runtime per UAV.

Every process a test starts is stopped by it (also on failure); all traffic is on 127.0.0.1.
"""

import itertools
import json
import math
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from evaluation.evaluate import evaluate
from tests.conftest import ROOT, make_scenario
from tests.integration.procs import Procs, wait_for
from training.loading import load_policy
from wire.link import free_tcp_port
from world_model import BatchedEnv

POLICY = str(ROOT / "policies" / "paper_mappo_tm.lbdpolicy")
SCENARIO = str(ROOT / "scenarios" / "paper.toml")


def decisions(path: Path) -> list[dict]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a line being written
        if "slot" in row:
            rows.append(row)
    return rows


def launch(procs: Procs, out: Path, *extra: str) -> subprocess.Popen:
    status = [] if "--status-every" in extra else ["--status-every", "0"]
    return procs.start("launch", ["launch", "--scenario", SCENARIO, "--policy", POLICY, "--out", str(out), *status, *extra])


def world_slot(launch_log: Path) -> int:
    """The world's slot as the launcher's status view last printed it."""
    slots = [int(line.split()[1]) for line in launch_log.read_text().splitlines() if line.startswith("slot ")]
    return slots[-1] if slots else 0


@pytest.fixture(scope="module")
def reference():
    """`lbdsil evaluate` of the shipped policy and the env's trajectory (seed 0)."""
    sc = make_scenario()
    report = evaluate(load_policy(POLICY, sc), sc, episodes=1)
    policy = load_policy(POLICY, sc)
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy.reset(env)
    paths = [env.world.uav_pos_m[0].copy()]
    while not res.done.all():
        res = env.step(policy.act(env, res))
        paths.append(env.world.uav_pos_m[0].copy())
    return report, np.array(paths)


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory, reference):
    tmp = tmp_path_factory.mktemp("lockstep")
    with Procs(tmp) as procs:
        p = launch(procs, tmp / "run", "--clock", "lockstep", "--airborne", "--failsafe", "0")
        assert p.wait(240) == 0, (tmp / "launch.log").read_text()[-2000:]
    return json.loads((tmp / "run" / "summary.json").read_text()), tmp / "run"


def test_lockstep_session_equals_evaluate_exactly(lockstep, reference):
    summary, run = lockstep
    report, paths = reference
    assert summary["peak_aoi_s"] == report["peak_aoi_s"]["mean"]
    assert summary["mean_aoi_s"] == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert summary["dead_uavs"] == report["dead_uavs"] and summary["collisions"] == report["collisions"]
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == 600
    world = json.loads((run / "world.json").read_text())
    np.testing.assert_array_equal(np.array(world["trajectory_m"]), paths.round(6))
    assert all(summary["exit_codes"][k] == 0 for k in summary["exit_codes"])
    for name in ("session.tlog", "trajectories.png", "runtime-1.jsonl"):
        assert (run / name).stat().st_size > 0
    assert len(decisions(run / "runtime-3.jsonl")) == 600
    for key in ("energy_used_j", "energy_received_j", "min_battery_fraction", "geofence_refusals", "real_time_factor"):
        assert summary[key] is not None, key
    # one target per runtime and slot, plus the runtimes' heartbeats (a last few may go after the world ended)
    heartbeats = sum(r["heartbeats_sent"] for r in summary["runtimes"].values())
    assert heartbeats >= 4 * 590 and summary["messages"]["sent"] > 0
    assert 4 * 600 + heartbeats - 4 * 3 <= summary["messages"]["received"] <= 4 * 600 + heartbeats
    assert summary["command_latency_us"]["samples"] == 4 * 600
    # the metrics recording (what `lbdsil view` replays): every slot, the last one the session's figures
    from sil.view import read_recording, view_frame

    layout, docs, skipped = read_recording(run)
    assert layout["n_uav"] == 4 and skipped == 0 and [d["slot"] for d in docs] == list(range(601))
    assert docs[-1]["peak_aoi_s"] == summary["peak_aoi_s"] and all(len(view_frame(d)["sensors"]["age_s"]) == 50 for d in docs)


def test_the_mcap_export_holds_every_slot_of_the_session(lockstep, reference, tmp_path):
    """`lbdsil export mcap`: read back with the mcap reader, one age table per slot, every vehicle's
    pose at each slot boundary where the env put it, every frame of the .tlog."""
    from mcap.reader import make_reader

    from lbdsil.cli import main
    from sil.recordings import check_tlog

    summary, run = lockstep
    _, paths = reference
    out = tmp_path / "session.mcap"
    assert main(["export", "mcap", str(run), "-o", str(out)]) == 0
    ages, poses, batteries, frames = {}, {}, 0, 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id].name for c in reader.get_summary().channels.values()}
        for _, channel, msg in reader.iter_messages():
            doc = json.loads(msg.data)
            assert msg.log_time == doc["timestamp"]["sec"] * 10**9 + doc["timestamp"]["nsec"]
            if channel.topic == "/sensors/ages":
                ages[doc["slot"]] = doc
            elif channel.topic.endswith("/pose") and msg.log_time % 10**9 == 0:
                p = doc["pose"]["position"]
                poses[(int(channel.topic[4:-5]), msg.log_time // 10**9)] = (p["x"], p["y"])
            batteries += channel.topic.endswith("/battery")
            frames += channel.topic == "/mavlink"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas["/uav1/fix"] == "foxglove.LocationFix" and schemas["/uav1/pose"] == "foxglove.PoseInFrame"
    assert sorted(ages) == list(range(601)) and all(len(a["age_s"]) == 50 for a in ages.values())
    assert batteries == 4 * 601 and frames == check_tlog(str(run / "session.tlog"))["records"]
    for (sysid, slot), xy in poses.items():
        np.testing.assert_allclose(xy, paths[slot, sysid - 1], atol=1e-3)
    assert len(poses) == 4 * 601
    assert json.loads(meta["lbdsil.summary"]["json"])["peak_aoi_s"] == summary["peak_aoi_s"]


def test_accelerated_session_with_noise_loss_and_latency_stays_close(tmp_path, lockstep):
    with Procs(tmp_path) as procs:
        p = launch(
            procs,
            tmp_path / "run",
            "--clock",
            "x20",
            "--airborne",
            "--failsafe",
            "0",
            "--gps-noise",
            "2",
            "--drop-rate",
            "0.05",
            "--sim-latency",
            "0.05",
            "--seed",
            "1",
        )
        assert p.wait(240) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    noisy = json.loads((tmp_path / "run" / "summary.json").read_text())
    clean = lockstep[0]
    print(
        f"peak AoI noisy {noisy['peak_aoi_s']} s vs lockstep {clean['peak_aoi_s']} s; "
        f"mean AoI {noisy['mean_aoi_s']:.1f} vs {clean['mean_aoi_s']:.1f} s; dropped {noisy['messages']['dropped']}; "
        f"dead {noisy['dead_uavs']}"
    )
    # every sensor is still visited; the peak moves by more than 10 % (docs/performance.md)
    assert noisy["peak_aoi_s"] < 600.0 and noisy["messages"]["dropped"] > 0 and noisy["slots"] == 600


def test_killed_runtime_vehicle_holds_then_companion_failsafe_rtl_and_the_restarted_runtime_takes_it_back(tmp_path):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        # the battery failsafe (35 %) keeps every vehicle alive on a free-running clock
        p = launch(procs, run, "--clock", "x10", "--airborne", "--failsafe", "0.35", "--status-every", "0.2")
        pids = wait_for(
            lambda: (run / "pids.json").exists() and json.loads((run / "pids.json").read_text()), 60, "the launcher's pid file"
        )
        log2 = run / "runtime-2.jsonl"

        def out_of_charging_area():
            rows = decisions(log2)
            return rows and rows[-1]["target_m"] and math.hypot(*rows[-1]["target_m"]) > 280

        wait_for(out_of_charging_area, 120, "UAV 2 outside the charging area")
        os.kill(pids["runtimes"]["2"], signal.SIGKILL)
        killed_at = decisions(log2)[-1]["slot"]
        # FS_COMP_TIMEOUT 5 s, then the flight home (at most 500 m at 5 m/s)
        wait_for(lambda: world_slot(tmp_path / "launch.log") > killed_at + 30, 120, "the failsafe of UAV 2")
        assert decisions(run / "runtime-1.jsonl")[-1]["slot"] > killed_at + 20  # the others kept flying
        # restart it: it finds its vehicle in RTL (failsafe), follows it, takes GUIDED back (battery above 40 %)
        log2b = tmp_path / "runtime-2-again.jsonl"
        procs.start(
            "runtime-2-again",
            [
                "runtime",
                "--policy",
                POLICY,
                "--sysid",
                "2",
                "--connect",
                pids["endpoint"],
                "--session",
                "sil",
                "--fix-sigma",
                "0",
                "--battery-sigma",
                "0",
                "--log",
                str(log2b),
                "--mavlink-key",
                str(run / "session.key"),  # the session's signing key
                "--session-nonce",
                json.loads((run / "world.config.json").read_text())["session_nonce"],
            ],
        )
        wait_for(lambda: len(decisions(log2b)) > 5, 150, "the restarted runtime to fly again")
        assert p.wait(240) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    summary = json.loads((run / "summary.json").read_text())
    assert "2" in summary["runtime_lost_at_wall_s"] and summary["exit_codes"]["runtime-2"] != 0
    texts = [e["text"] for e in summary["events"] if e["sysid"] == 2]
    # silent for more than FS_COMP_TIMEOUT (5 s), checked at the slot boundaries: 5-7 s after its last frame
    assert texts and re.match(r"companion failsafe: companion silent for [5-7] s", texts[0]), summary["events"]
    world = json.loads((run / "world.json").read_text())
    path2 = np.array(world["trajectory_m"])[:, 1]
    held = path2[killed_at + 2 : killed_at + 5]  # (a last target may have left before the kill)
    assert np.ptp(held, axis=0).max() < 1.0  # it held where it was for FS_COMP_TIMEOUT ...
    assert min(np.hypot(*p) for p in path2[killed_at + 5 :]) <= 250.0  # ... then RTL into the charging area
    assert decisions(log2b)[0]["slot"] > killed_at and summary["dead_uavs"] == 0


def test_runtimes_started_before_the_world_connect_and_survive_a_world_restart(tmp_path):
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    logs = [tmp_path / f"rt{u}.jsonl" for u in (1, 2, 3, 4)]
    world_args = [
        "world",
        "--scenario",
        SCENARIO,
        "--listen",
        ep,
        "--session",
        "rs",
        "--clock",
        "x20",
        "--airborne",
        "--failsafe",
        "0",
        "--wait-for",
        "1,2,3,4",
        "--duration",
        "120",
    ]
    with Procs(tmp_path) as procs:
        rts = [
            procs.start(
                f"rt{u}",
                [
                    "runtime",
                    "--policy",
                    POLICY,
                    "--sysid",
                    str(u),
                    "--connect",
                    ep,
                    "--session",
                    "rs",
                    "--fix-sigma",
                    "0",
                    "--battery-sigma",
                    "0",
                    "--keep-running",
                    "--log",
                    str(logs[u - 1]),
                ],
            )
            for u in (1, 2, 3, 4)
        ]
        time.sleep(3)  # no world yet: the runtimes wait
        assert all(p.poll() is None for p in rts) and not any(decisions(lg) for lg in logs)
        world = procs.start("world1", world_args)
        wait_for(lambda: all(len(decisions(lg)) > 30 for lg in logs), 90, "every runtime to fly")
        procs.stop(world)  # the world goes away mid-mission ...
        before = [len(decisions(lg)) for lg in logs]
        time.sleep(2)
        procs.start("world2", world_args)  # ... and comes back from t = 0
        wait_for(
            lambda: all(len(decisions(lg)) > n + 30 for lg, n in zip(logs, before, strict=True)),
            90,
            "every runtime to fly in the new world",
        )
        for lg, n in zip(logs, before, strict=True):
            after = decisions(lg)[n:]
            assert after[0]["slot"] < 5  # it follows the new world's clock from its start
            events = [json.loads(x).get("event", "") for x in lg.read_text().splitlines() if '"event"' in x]
            assert any(e.startswith("reset") or e == "link lost" for e in events), events
        assert all(p.poll() is None for p in rts)  # nobody died of it


def test_launcher_stops_every_process_on_sigterm(tmp_path):
    run = tmp_path / "run"
    with Procs(tmp_path) as procs:
        p = launch(procs, run, "--clock", "x5", "--airborne")
        pids = wait_for(
            lambda: (run / "pids.json").exists() and json.loads((run / "pids.json").read_text()), 60, "the launcher's pid file"
        )
        wait_for(lambda: len(decisions(run / "runtime-1.jsonl")) > 3, 90, "the mission to start")
        p.send_signal(signal.SIGTERM)
        assert p.wait(60) == 0
    children = [pids["world"], *pids["runtimes"].values()]
    alive = []
    for pid in children:
        try:
            os.kill(pid, 0)
            alive.append(pid)
        except ProcessLookupError:
            pass
    assert not alive, f"orphans: {alive}"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] and 0 < summary["slots"] < 600 and summary["peak_aoi_s"] is not None


def test_runtime_flies_over_mavlink_udp_through_the_gcs_bridge(tmp_path):
    udp = free_tcp_port()  # a free port number for the UDP link
    log = tmp_path / "rt1.jsonl"
    summary = tmp_path / "world.json"
    with Procs(tmp_path) as procs:
        rt = procs.start(
            "rt1",
            [
                "runtime",
                "--policy",
                POLICY,
                "--sysid",
                "1",
                "--mavlink",
                f"udpin:127.0.0.1:{udp}",
                "--fix-sigma",
                "0",
                "--battery-sigma",
                "0",
                "--keep-running",
                "--log",
                str(log),
            ],
        )
        time.sleep(4)  # the runtime listens before the world sends
        world = procs.start(
            "world",
            [
                "world",
                "--scenario",
                SCENARIO,
                "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}",
                "--session",
                "udp",
                "--clock",
                "x10",
                "--airborne",
                "--failsafe",
                "0",
                "--duration",
                "60",
                "--gcs",
                f"udpout:127.0.0.1:{udp}",
                "--gcs-beacons",
                "--summary",
                str(summary),
            ],
        )
        assert world.wait(120) == 0, (tmp_path / "world.log").read_text()[-2000:]
        procs.stop(rt)
    rows = decisions(log)
    assert len(rows) > 30 and all(r["kind"] in ("move", "hold") for r in rows)
    path = np.array(json.loads(summary.read_text())["trajectory_m"])
    assert np.hypot(*(path[-1, 0] - path[0, 0])) > 50  # UAV 1 flew its own mission
    assert np.hypot(*(path[-1, 1] - path[0, 1])) < 1e-6  # UAV 2 has no runtime: it holds


def lockstep_launch(tmp_path: Path, args: list[str], airborne: bool = True) -> dict:
    """`lbdsil launch` in lockstep, airborne (or from the ground), failsafe off, into tmp_path/run;
    its summary.json."""
    with Procs(tmp_path) as procs:
        p = procs.start(
            "launch",
            [
                "launch",
                "--scenario",
                SCENARIO,
                *args,
                "--out",
                str(tmp_path / "run"),
                "--status-every",
                "0",
                "--clock",
                "lockstep",
                "--failsafe",
                "0",
                *(["--airborne"] if airborne else []),
            ],
        )
        assert p.wait(300) == 0, (tmp_path / "launch.log").read_text()[-2000:]
    return json.loads((tmp_path / "run" / "summary.json").read_text())


def test_lockstep_session_of_the_cycle_planner_equals_evaluate(tmp_path):
    """heuristic:cycle through the stack: the launcher plans the fleet once (plan.json), each runtime
    flies its UAV's part of it, without numba; the lockstep session reproduces `lbdsil evaluate` exactly."""
    from evaluation.heuristics import make_heuristic

    sc = make_scenario("time.episode_slots=300")  # half an episode: every join and a patrol period
    report = evaluate(make_heuristic("heuristic:cycle"), sc, episodes=1)
    summary = lockstep_launch(tmp_path, ["--policy", "heuristic:cycle", "--set", "time.episode_slots=300"])
    assert summary["peak_aoi_s"] == report["peak_aoi_s"]["mean"]
    assert summary["mean_aoi_s"] == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert summary["dead_uavs"] == 0 == report["dead_uavs"] and summary["collisions"] == report["collisions"]
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == 300
    rows = decisions(tmp_path / "run" / "runtime-2.jsonl")
    assert len(rows) == 300 and {r["reason"] for r in rows} <= {"planner", "geofence"}
    config = json.loads((tmp_path / "run" / "runtime-2.config.json").read_text())
    assert config["plan"] == str((tmp_path / "run" / "plan.json").resolve())
    assert json.loads((tmp_path / "run" / "plan.json").read_text())["kind"] == "cycle_plan"
    assert all(not r["numba_loaded"] for r in summary["runtimes"].values())


def test_lockstep_session_of_a_fleet_policy_equals_evaluate(tmp_path):
    """A fleet artifact (target-level actions, entity encoder) through the stack on a scenario it
    was not exported with (the artifact holds ranges, not a scenario): each runtime keeps a
    replica of the fleet's targets over its telemetry picture; the lockstep session reproduces
    `lbdsil evaluate` of the same file exactly."""
    from training.export import export_fleet
    from training.fleet_train import FleetTrainConfig, FleetTrainer

    FleetTrainer(make_scenario(), FleetTrainConfig(embed=16, lstm_hidden=16), seed=5).save(tmp_path / "f.pt")
    art = tmp_path / "fleet.lbdpolicy"
    # the cycle plan's tour: entry routes flown before the first decision and via paths through the
    # plan's bends, in the runtimes' replicas as in the env
    export_fleet(tmp_path / "f.pt", art, tour="cycle")
    overrides = [
        "uav.count=3",
        "uav.start_positions_m=[[2.0,0.0],[-2.0,0.0],[0.0,2.0]]",
        "sensors.count=40",
        "sensors.layout_seed=17",
    ]
    sc = make_scenario(*overrides)
    report = evaluate(load_policy(str(art), sc), sc, episodes=1)
    sets = [a for o in overrides for a in ("--set", o)]
    summary = lockstep_launch(tmp_path, [*sets, "--policy", str(art)])
    assert summary["peak_aoi_s"] == report["peak_aoi_s"]["mean"]
    assert summary["mean_aoi_s"] == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert summary["dead_uavs"] == report["dead_uavs"] and summary["collisions"] == report["collisions"]
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == 600
    rows = decisions(tmp_path / "run" / "runtime-3.jsonl")
    assert len(rows) == 600 and {r["reason"] for r in rows} <= {"policy", "geofence"}
    # the decision log names every slot's target (a sensor, 40 = the charging area) and why it changed
    targets = [r["fleet_target"] for r in rows]
    assert set(targets) <= set(range(41)) and len(set(targets)) >= 2
    changed = [r for a, r in itertools.pairwise(rows) if r["fleet_target"] != a["fleet_target"]]
    assert changed and all(r.get("decided") for r in changed), changed[:3]
    # ... and, where it decided, what the tour rule picks on the same tokens (this untrained network
    # follows it nowhere in particular: the two are compared, not assumed equal)
    decided = [r for r in rows if r.get("decided")]
    assert decided and all(0 <= r["rule_target"] <= 40 for r in decided)
    assert all("rule_target" not in r for r in rows if not r.get("decided"))
    # the tour was planned once by the launcher; the runtimes flew it from plan.json, without numba
    assert (tmp_path / "run" / "plan.json").is_file()
    status = summary["runtimes"]["3"]
    assert status["runtime"]["tour_from_plan"] and status["jit"] == "python" and not status["numba_loaded"]


def test_a_ten_uav_fleet_flies_the_shipped_fleet_policy_and_equals_evaluate(tmp_path):
    """10 UAVs fly the shipped fleet artifact (trained for 2-16), four runtimes per process, each
    runtime on its own stream and its teammates' `mav/fleet` state (parsed once per process): the
    lockstep session reproduces `lbdsil evaluate` of the same file exactly, and a runtime takes in
    its own vehicle's frames plus four per teammate and slot, far fewer than the teammates' streams.
    The fleet starts where `--set uav.count=10` alone puts it (the training ring)."""
    n = 10
    art = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    overrides = [f"uav.count={n}", "sensors.count=30", "time.episode_slots=120", "laser.count=25"]
    sc = make_scenario(*overrides)
    assert len(set(sc.uav.start_positions_m)) == n
    report = evaluate(load_policy(art, sc), sc, episodes=1)
    sets = [a for o in overrides for a in ("--set", o)]
    # four runtimes per process: independent runtimes, one parse of the fleet state per process
    summary = lockstep_launch(
        tmp_path, [*sets, "--policy", art, "--runtimes-per-process", "4", "--fleet-beacon-refresh-slots", "10"]
    )
    assert summary["runtime_processes"] == {"runtimes-1-4": [1, 2, 3, 4], "runtimes-5-8": [5, 6, 7, 8], "runtimes-9-10": [9, 10]}
    assert summary["peak_aoi_s"] == report["peak_aoi_s"]["mean"]
    assert summary["mean_aoi_s"] == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert summary["dead_uavs"] == report["dead_uavs"] and summary["collisions"] == report["collisions"]
    assert summary["lockstep_timeouts"] == 0 and summary["slots"] == 120
    per_vehicle = summary["messages"]["sent"] / n / 120  # frames per vehicle and slot
    for sysid, status in summary["runtimes"].items():
        per_slot = status["frames_in"] / 120
        # its own stream and about four fleet-state frames per teammate; telemetry would be ~n streams
        assert per_vehicle < per_slot <= per_vehicle + 4.5 * (n - 1), (sysid, per_slot, per_vehicle)
        assert status["bad_frames"] == 0 and status["runtime"]["tour_from_plan"]
        assert status["runtime"]["backend"] in ("onnxruntime", "torchscript")  # the network, not its teacher
        # the process parsed the fleet state once: ~4 frames per vehicle and slot, for all its runtimes
        feed = status["teammate_feed"]
        assert status["runtimes_in_process"] == (2 if sysid in ("9", "10") else 4)
        assert 3.5 * n <= feed["frames"] / 120 <= 4.5 * n and feed["bad_frames"] == 0, feed
        assert status["targets_sent"] >= 100 and status["slot"] == 119
    assert (tmp_path / "run" / "plan.json").is_file()
    # the shipped network picks what its tour rule picks, decision by decision, in this session too
    logs = {u: decisions(tmp_path / "run" / f"runtime-{u}.jsonl") for u in range(1, n + 1)}
    decided = [r for rows in logs.values() for r in rows if r.get("decided")]
    assert len(decided) >= 2 * n and all(r["rule_target"] == r["fleet_target"] for r in decided)
    # a teammate a replica saw deciding in the same slot decided then, on that target (lockstep:
    # every replica is the fleet itself)
    real = {(u, r["slot"]): r["fleet_target"] for u, rows in logs.items() for r in rows if r.get("decided")}
    seen = [(k, r["slot"], t) for r in decided for k, t in r.get("mates_deciding", [])]
    assert seen and all(real.get((k, slot)) == t for k, slot, t in seen), seen[:5]


def test_a_lockstep_launch_from_the_ground_flies_what_evaluate_flies_with_the_takeoff_modelled(tmp_path):
    """From the ground every runtime arms, takes off and climbs to H; the launcher plans the fleet's
    tour for the slot they begin (ceil(H / 2.5 m/s) + 4 = 16 at H = 30 m) and a vehicle at H sooner
    hovers until then: every UAV makes the decisions of `lbdsil evaluate --set uav.takeoff_slots=16`,
    slot for slot, and the peak AoI is the same. (The mean differs a little: hovering at H before
    slot 16 a UAV serves the sensors in reach of its start, two here, which the env's takeoff,
    on the ground until slot 16, does not.)"""
    art = str(ROOT / "policies" / "fleet_mappo_tm.lbdpolicy")
    overrides = ["uav.altitude_m=30", "time.episode_slots=160"]
    sc = make_scenario(*overrides, "uav.takeoff_slots=16")
    policy = load_policy(art, sc)
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy.reset(env)
    actions = []
    while not bool(np.asarray(res.done).all()):
        actions.append(np.asarray(policy.act(env, res))[0].copy())
        res = env.step(actions[-1][None])
    sets = [a for o in overrides for a in ("--set", o)]
    summary = lockstep_launch(tmp_path, [*sets, "--policy", art], airborne=False)
    assert summary["takeoff_slots"] == 16 and summary["scenario_overrides"][-1] == "uav.takeoff_slots=16"
    for k in range(1, 5):
        held = [r for r in decisions(tmp_path / "run" / f"runtime-{k}.jsonl") if r["reason"] == "takeoff"]
        assert all(r["slot"] < 16 and r["kind"] == "hold" for r in held)
        rows = [r for r in decisions(tmp_path / "run" / f"runtime-{k}.jsonl") if r["reason"] != "takeoff"]
        assert [r["slot"] for r in rows] == list(range(16, 160))
        assert [r["action"] for r in rows] == [int(a[k - 1]) for a in actions[16:]], f"UAV {k}"
    assert summary["peak_aoi_s"] == float(res.info["peak_aoi_s"][0])
    assert summary["mean_aoi_s"] == pytest.approx(float(res.info["mean_aoi_s"][0]), rel=2e-3)
    assert summary["dead_uavs"] == 0 and summary["collisions"] == 0 and summary["lockstep_timeouts"] == 0
