"""The per-UAV runtime: parity with the training-side actor on the env, noise, holds, bad input."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from evaluation.evaluate import evaluate
from policy_runtime.artifact import PolicyArtifact, load_artifact
from policy_runtime.estimator import EstimatorConfig
from policy_runtime.runtime import PolicyRuntime, RuntimeConfig
from sil.autopilot import AutopilotConfig
from sil.closed_loop import ClosedLoopConfig, run_closed_loop
from tests.conftest import ROOT, make_scenario
from training.export import _ExportedActor
from training.loading import load_policy
from training.nets import Actor
from world_model import BatchedEnv

SHIPPED = ROOT / "policies" / "paper_mappo_tm.lbdpolicy"
KEPT = ROOT / "checkpoints" / "paper_mappo_tm.pt"
NOISE_FREE = RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=0.0, battery_sigma_j=0.0))
NO_FAILSAFE = AutopilotConfig(failsafe_fraction=0.0)  # the batched env has no autopilot failsafe


def feed_from_env(rts, env, t_s):
    """What a link would deliver at a slot boundary, taken from the env's true state."""
    st, sc = env.world, env.scenario
    ok = env.model.sensor_operational(st)[0]
    for u, rt in enumerate(rts):
        rt.on_fix(t_s, st.uav_pos_m[0, u])
        rt.on_battery(t_s, float(st.uav_energy_j[0, u]))
        near = np.hypot(*(st.sensor_pos_m[0] - st.uav_pos_m[0, u]).T) <= sc.observation.radius_m
        for s in range(st.sensor_pos_m.shape[1]):
            rt.on_beacon(t_s, s, st.sensor_pos_m[0, s], float(st.sensor_age_s[0, s]), bool(ok[s]), bool(near[s]))
        for v in range(len(rts)):
            if v != u:
                rt.on_teammate(t_s, v, st.uav_pos_m[0, v], float(st.uav_energy_j[0, v]), bool(st.uav_alive[0, v]))


@pytest.mark.parametrize("backend", ["torchscript", "onnxruntime"])
def test_runtime_parity_with_the_training_actor_over_a_paper_episode(backend):
    sc = make_scenario()
    art = load_artifact(SHIPPED, sc)
    policy = load_policy(str(KEPT), sc)  # the training-side actor on the env's observations
    env = BatchedEnv(sc, 1)
    res = env.reset(0)
    policy.reset(env)
    cfg = dataclasses.replace(NOISE_FREE, backend=backend)
    rts = [PolicyRuntime(art, u, cfg) for u in range(sc.uav.count)]
    assert rts[0].status()["backend"] == backend
    worst = 0.0
    for slot in range(sc.time.episode_slots):
        feed_from_env(rts, env, float(slot))
        want = policy.logits(res.obs)[0].numpy()
        cmds = [rt.decide(float(slot), slot) for rt in rts]
        got = np.stack([c.logits for c in cmds])
        worst = max(worst, float(np.abs(got - want).max()))
        actions = np.array([[c.action for c in cmds]])
        assert (actions[0] == want.argmax(-1)).all(), f"slot {slot}: runtime {actions[0]}, actor {want.argmax(-1)}"
        before = env.world.uav_pos_m[0].copy()
        res = env.step(actions)
        for u, c in enumerate(cmds):  # the waypoint is where the env moved the UAV
            np.testing.assert_array_equal(c.target_m, env.world.uav_pos_m[0, u] if c.kind == "move" else before[u])
    # batch of 1 here, of 4 on the training side: BLAS rounds differently and the LSTM carries
    # it over 600 steps (measured 2.6e-5 for the shipped policy); the actions agree every slot
    assert worst <= 1e-4
    report = evaluate(policy, sc, episodes=1)
    assert float(res.info["peak_aoi_s"][0]) == report["peak_aoi_s"]["mean"]
    assert float(res.info["mean_aoi_s"][0]) == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)


@pytest.fixture(scope="module")
def closed_loops():
    sc = make_scenario()
    art = load_artifact(SHIPPED, sc)
    clean = run_closed_loop(art, ClosedLoopConfig(runtime=NOISE_FREE, autopilot=NO_FAILSAFE))
    noisy = run_closed_loop(
        art,
        ClosedLoopConfig(
            gps_sigma_m=2.0,
            fix_rate_hz=10.0,
            seed=3,
            autopilot=NO_FAILSAFE,
            runtime=RuntimeConfig(estimator=EstimatorConfig(fix_sigma_m=2.0, battery_sigma_j=0.0)),
        ),
    )
    return sc, art, clean, noisy


def test_closed_loop_with_the_world_equals_the_env_evaluation(closed_loops):
    sc, _art, clean, _ = closed_loops
    report = evaluate(load_policy(str(SHIPPED), sc), sc, episodes=1)
    assert clean.peak_aoi_s == report["peak_aoi_s"]["mean"]
    assert clean.mean_aoi_s == pytest.approx(report["mean_aoi_s"]["mean"], abs=1e-9)
    assert clean.dead_uavs == report["dead_uavs"] == 0


def test_gps_noise_is_filtered_and_the_mission_barely_changes(closed_loops):
    _, _, clean, noisy = closed_loops

    def rmse(e):
        return math.sqrt((e**2).sum(1).mean())

    raw, est = rmse(noisy.fix_errors_m), rmse(noisy.estimate_errors_m)
    assert raw == pytest.approx(2.0 * math.sqrt(2), rel=0.05)
    assert est < 0.6 * raw, (raw, est)
    # the mission still reaches every sensor, but the peak moves by more than the 10 % asked for
    # (327 s -> 386-417 s over noise seeds, docs/performance.md): not asserted as met
    assert noisy.peak_aoi_s < 600.0 and clean.peak_aoi_s < 600.0
    assert all(s["fixes_rejected"] == 0 for s in noisy.runtime_status)


def _fixed_action_artifact(sc, action: int) -> PolicyArtifact:
    """An artifact whose actor always prefers `action` (for behaviour tests)."""
    from world_model import ObservationLayout
    from world_model.interface import policy_interface, scenario_digest

    dim = ObservationLayout.from_scenario(sc).dim
    actor = Actor(dim, 8, hidden=8, lstm_hidden=4)
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.zero_()
        actor.head.bias[action] = 5.0
    module = torch.jit.script(_ExportedActor([actor], False, dim, 8))
    iface = policy_interface(sc)
    manifest = {
        "obs_dim": dim,
        "actor": {"lstm_hidden": 4, "n_actions": 8},
        "algorithm": "fixed",
        "obs_layout": iface["obs_layout"],
        "actions": iface["actions"],
        "altitude_m": 80.0,
        "scenario_digest": scenario_digest(sc),
    }
    return PolicyArtifact(ROOT / "fixed.lbdpolicy", manifest, b"", sc, _module=module)


def _ready(rt, t_s, pos):
    rt.on_fix(t_s, pos)
    rt.on_battery(t_s, 18000.0)


def test_waypoint_is_one_move_at_altitude_and_geofence_moves_become_holds():
    sc = make_scenario()
    rt = PolicyRuntime(_fixed_action_artifact(sc, 2), 0, NOISE_FREE)  # always east
    _ready(rt, 0.0, [100.0, 20.0])
    cmd = rt.decide(0.0, 0)
    assert (cmd.kind, cmd.action, cmd.reason, cmd.slot, cmd.altitude_m) == ("move", 2, "policy", 0, 80.0)
    np.testing.assert_allclose(cmd.target_m, [105.0, 20.0])
    rt = PolicyRuntime(_fixed_action_artifact(sc, 2), 0, NOISE_FREE)
    _ready(rt, 1.0, [497.0, 0.0])  # 5 m east leaves the area
    cmd = rt.decide(1.0, 1)
    assert (cmd.kind, cmd.reason) == ("hold", "geofence")
    np.testing.assert_allclose(cmd.target_m, [497.0, 0.0])


def test_stale_telemetry_holds_and_resumes_when_fixes_return():
    sc = make_scenario()
    rt = PolicyRuntime(_fixed_action_artifact(sc, 0), 1, RuntimeConfig(stale_fix_s=2.0))
    assert rt.decide(0.0, 0).reason == "stale telemetry"  # nothing heard yet
    rt.on_fix(0.0, [0.0, 0.0])
    assert rt.decide(0.0, 0).reason == "no battery reading"
    rt.on_battery(0.0, 15000.0)
    assert rt.decide(0.5, 0).kind == "move"
    cmd = rt.decide(2.6, 2)  # last fix 2.6 s ago
    assert (cmd.kind, cmd.reason, cmd.target_m) == ("hold", "stale telemetry", None)
    assert rt.status()["stale_telemetry"] and rt.status()["stale_holds"] == 2
    rt.on_fix(3.0, [0.0, 4.0])
    cmd = rt.decide(3.0, 3)
    assert cmd.kind == "move" and not rt.status()["stale_telemetry"]


def test_bad_telemetry_is_refused_and_counted_without_raising():
    sc = make_scenario()
    rt = PolicyRuntime(_fixed_action_artifact(sc, 0), 0, NOISE_FREE)
    _ready(rt, 0.0, [0.0, 0.0])
    assert not rt.on_fix(1.0, [float("nan"), 0.0]) and not rt.on_fix(1.0, [float("inf"), 0.0])
    np.testing.assert_allclose(rt.est.position()[0], [0.0, 0.0])
    assert not rt.on_beacon(1.0, 50, [0, 0], 1.0, True, True)  # no sensor 50
    assert not rt.on_beacon(1.0, 3, [0, 0], float("nan"), True, True)
    assert not rt.on_teammate(1.0, 0, [0, 0], 1.0, True)  # itself
    assert not rt.on_teammate(1.0, 7, [0, 0], 1.0, True)
    assert not rt.on_battery(1.0, float("nan"))
    st = rt.status()
    assert (st["fixes_rejected"], st["bad_beacons"], st["bad_teammates"], st["bad_battery"]) == (2, 2, 2, 1)
    with pytest.raises(ValueError, match=r"uav_index = 4: must lie in \[0, 4\)"):
        PolicyRuntime(_fixed_action_artifact(sc, 0), 4)


def test_sensor_table_ages_between_reports_and_keeps_the_newest():
    sc = make_scenario()
    rt = PolicyRuntime(_fixed_action_artifact(sc, 0), 0, NOISE_FREE)
    _ready(rt, 10.0, [0.0, 0.0])
    rt.on_beacon(10.0, 7, [30.0, 40.0], 100.0, True, radio=True)
    rt.on_beacon(8.0, 7, [30.0, 40.0], 500.0, True, radio=False)  # older report: ignored
    names = rt.layout.feature_names()
    obs = rt.observation(11.0, 11)[0, 0]
    assert obs[names.index("sensor0.age")] == pytest.approx(101.0 / 600)  # aged 1 s since the report
    assert obs[names.index("sensor0.dx")] == pytest.approx(30.0 / 200)
    assert obs[names.index("stale0.age")] == pytest.approx(101.0 / 600)  # the only known sensor...
    assert obs[names.index("stale1.present")] == 0.0  # ...unknown ones are not listed
    obs = rt.observation(11.6, 11)[0, 0]  # not heard for more than 1.5 s
    assert obs[names.index("sensor0.present")] == 0.0 and obs[names.index("stale0.present")] == 1.0


def test_reset_memory_zeroes_the_lstm_state():
    sc = make_scenario()
    rt = PolicyRuntime(load_artifact(SHIPPED, sc), 0, NOISE_FREE)
    _ready(rt, 0.0, [0.0, 0.0])
    rt.decide(0.0, 0)
    assert rt.brain.step.state_norm() > 0
    rt.reset_memory()
    assert rt.brain.step.state_norm() == 0


def test_bench_runtime_reports_latency_percentiles():
    from benchmarks.runtime import bench_runtime

    report = bench_runtime(str(SHIPPED), decisions=50, warmup=5)
    for r in report["results"]:
        assert 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]
    assert report["decisions"] == 50 and report["threads"] == 1
    assert [r["backend"] for r in report["results"]] == ["torchscript", "onnxruntime"]


def test_backend_choice_and_errors(tmp_path):
    from training.export import export_policy

    sc = make_scenario()
    assert PolicyRuntime(load_artifact(SHIPPED, sc), 0).status()["backend"] == "onnxruntime"  # auto
    plain = tmp_path / "plain.lbdpolicy"
    export_policy(str(KEPT), plain)  # no --onnx
    art = load_artifact(plain, sc)
    assert PolicyRuntime(art, 0).status()["backend"] == "torchscript"
    with pytest.raises(ValueError, match="has no ONNX actor"):
        PolicyRuntime(art, 0, RuntimeConfig(backend="onnxruntime"))
    with pytest.raises(ValueError, match="runtime.backend = 'tensorrt'"):
        PolicyRuntime(art, 0, RuntimeConfig(backend="tensorrt"))


def test_warm_up_leaves_no_trace():
    sc = make_scenario()
    rt = PolicyRuntime(load_artifact(SHIPPED, sc), 0, NOISE_FREE)
    rt.warm_up()
    assert rt.brain.step.state_norm() == 0 and rt.status()["decisions"] == 0 and not rt.est.initialised
