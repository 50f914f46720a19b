"""The fleet policy: entity network, imitation + PPO on the semi-MDP, checkpoints and artifacts."""

import json
import zipfile

import numpy as np
import pytest
import torch

from evaluation.evaluate import evaluate
from fleet_brain.ranges import WorldRanges
from tests.conftest import make_scenario
from training.export import example_inputs, export_fleet
from training.fleet_net import FleetActor
from training.fleet_train import FleetTrainConfig, FleetTrainer
from training.loading import load_policy


def test_actor_is_equivariant_over_sensors_and_invariant_over_teammates():
    torch.manual_seed(0)
    actor = FleetActor(embed=16, lstm_hidden=24).eval()
    own, sens, smask, mates, mmask, allowed, h, c = example_inputs(actor, 3, 9, 4)
    with torch.no_grad():
        base, h1, _ = actor(own, sens, smask, mates, mmask, allowed, h, c)
        ps, pm = torch.randperm(9), torch.randperm(4)
        perm_allowed = torch.cat([allowed[:, :9][:, ps], allowed[:, 9:]], 1)
        got, h2, _ = actor(own, sens[:, ps], smask[:, ps], mates[:, pm], mmask[:, pm], perm_allowed, h, c)
    ok = perm_allowed
    torch.testing.assert_close(
        torch.where(ok, got, 0.0), torch.where(ok, torch.cat([base[:, :9][:, ps], base[:, 9:]], 1), 0.0), atol=1e-5, rtol=1e-5
    )
    torch.testing.assert_close(h1, h2, atol=1e-5, rtol=1e-5)
    assert torch.all(base[~allowed] == -1e9)  # forbidden targets can never be drawn
    with torch.no_grad():  # other sizes, same weights
        out, _, _ = actor(*example_inputs(actor, 2, 40, 0))
    assert out.shape == (2, 41)
    with pytest.raises(ValueError, match="allowed has shape"):
        actor(own, sens, smask, mates, mmask, allowed[:, :5], h, c)


SMALL = WorldRanges(uavs=(2, 3), sensors=(30, 34), area_radius_m=(450.0, 500.0), eta_le=(0.15, 0.25))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    cfg = FleetTrainConfig(
        num_envs=2, imitation_iters=2, ppo_iters=1, epochs=1, minibatches=2, embed=16, lstm_hidden=16, ranges=SMALL
    )
    tr = FleetTrainer(make_scenario(), cfg, seed=3)
    rows = []
    tr.train(log=rows.append)
    path = tmp_path_factory.mktemp("fleet") / "fleet.pt"
    tr.save(path)
    return tr, rows, path


def test_training_runs_imitation_then_ppo_and_counts_its_work(trained):
    _tr, rows, _ = trained
    assert [r["phase"] for r in rows] == ["imitation", "imitation", "ppo"]
    assert all(2 <= r["uavs"] <= 3 and 30 <= r["sensors"] <= 34 for r in rows)
    assert rows[-1]["env_steps"] == 3 * 2 * 600
    assert rows[-1]["decisions"] > rows[0]["decisions"] > 0
    assert 0 <= rows[1]["accuracy"] <= 1 and np.isfinite(rows[2]["vf"])
    assert rows[2]["w_local"] + rows[2]["w_global"] == pytest.approx(1.0)


def test_semi_mdp_rewards_discount_by_elapsed_slots():
    from evaluation.fleet_policy import FleetPolicy
    from training.fleet_rollout import NetChooser, rollout, slot_reward  # noqa: F401
    from world_model import BatchedEnv

    sc = make_scenario("uav.count=2", "uav.start_positions_m=[[2,0],[-2,0]]", "sensors.count=30")
    env = BatchedEnv(sc, 1)
    ch = NetChooser(FleetActor(16, 16), deterministic=True, record=True)
    seq, _ = rollout(env, FleetPolicy(ch), seed=0, gamma=0.9)
    slots = [ev["slot"] for ev in ch.events if 0 in ev["rows"]]
    k = int(seq["valid"][0].sum())
    assert k == len(slots)
    gaps = np.diff(slots + [600])
    np.testing.assert_allclose(seq["discount"][0, : k - 1].numpy(), 0.9 ** gaps[:-1], rtol=1e-5)
    assert seq["discount"][0, k - 1] == 0.0  # the last decision runs to the episode end


def test_checkpoint_loads_without_pickle_and_refuses_worlds_outside_its_ranges(trained, tmp_path):
    _, _, path = trained
    payload = torch.load(path, weights_only=True)  # plain tensors only: no code runs on load
    assert payload["kind"] == "fleet" and tuple(payload["ranges"]["uavs"]) == (2, 3)
    sc = make_scenario("uav.count=2", "uav.start_positions_m=[[2,0],[-2,0]]", "sensors.count=32")
    pol = load_policy(str(path), sc)
    r = evaluate(pol, sc, episodes=1)
    assert r["peak_aoi_s"]["mean"] > 0
    with pytest.raises(ValueError, match="sensors.count = 50 is outside"):
        load_policy(str(path), make_scenario("uav.count=2", "uav.start_positions_m=[[2,0],[-2,0]]"))


def test_artifact_flies_as_the_checkpoint_and_refuses_tampering(trained, tmp_path):
    _, _, path = trained
    art = tmp_path / "fleet.lbdpolicy"
    manifest = export_fleet(path, art)
    assert manifest["kind"] == "fleet" and manifest["onnx"]["max_abs_diff"] < 1e-4
    assert set(manifest["members"]) == {"actor.pt", "actor.onnx"}
    sc = make_scenario("uav.count=3", "uav.start_positions_m=[[2,0],[-2,0],[0,2]]", "sensors.count=30", "sensors.layout_seed=11")
    a = evaluate(load_policy(str(path), sc), sc, episodes=1)
    b = evaluate(load_policy(str(art), sc), sc, episodes=1)
    assert a["peak_aoi_s"]["mean"] == b["peak_aoi_s"]["mean"] and a["mean_aoi_s"] == b["mean_aoi_s"]
    # a member swapped behind the manifest's back is refused, naming the member
    bad = tmp_path / "bad.lbdpolicy"
    with zipfile.ZipFile(art) as z, zipfile.ZipFile(bad, "w") as out:
        for name in z.namelist():
            data = z.read(name)
            out.writestr(name, data if name != "actor.onnx" else data[:-8] + b"\0" * 8)
    with pytest.raises(ValueError, match="member actor.onnx does not match its SHA-256"):
        load_policy(str(bad), sc)
    # an entity layout this build does not encode is refused
    bad2 = tmp_path / "bad2.lbdpolicy"
    with zipfile.ZipFile(art) as z, zipfile.ZipFile(bad2, "w") as out:
        for name in z.namelist():
            data = z.read(name)
            if name == "manifest.json":
                m = json.loads(data)
                m["entity_layout"]["version"] = 99
                data = json.dumps(m).encode()
            out.writestr(name, data)
    with pytest.raises(ValueError, match="entity_layout.version = 99"):
        load_policy(str(bad2), sc)


def test_training_worlds_of_large_fleets_are_valid_and_drawn_as_asked():
    """Fleets up to 64: the start ring keeps neighbours 1.5 separations apart, the beams grow with
    the fleet, and log-uniform draws give small fleets their share."""
    from training.fleet_train import sample_world

    base = make_scenario()
    rng = np.random.default_rng(0)
    ranges = WorldRanges(uavs=(2, 64), log_uavs=True, beams_per_uav=2.5)
    sizes = []
    for _ in range(300):
        sc, _, _ = sample_world(base, ranges, rng)
        U = sc.uav.count
        sizes.append(U)
        assert 2 <= U <= 64 and sc.laser.count == max(base.laser.count, int(np.ceil(2.5 * U)))
        starts = np.asarray(sc.uav.start_positions_m)
        gaps = np.linalg.norm(starts[:, None] - starts[None], axis=-1)[~np.eye(U, dtype=bool)]
        assert gaps.min() >= 1.5 * sc.uav.min_separation_m - 1e-9 or U <= 9  # (2 m ring: as before)
    sizes = np.array(sizes)
    # log-uniform over [2, 65): P(U < 8) = log(4) / log(32.5) ~ 0.40, P(U >= 32) ~ 0.20
    assert 0.32 < np.mean(sizes < 8) < 0.48 and 0.13 < np.mean(sizes >= 32) < 0.27
    with pytest.raises(ValueError, match="ranges.beams_per_uav"):
        WorldRanges(beams_per_uav=-1.0).validate()


def test_train_config_names_bad_fields():
    with pytest.raises(ValueError, match="fleet.num_envs"):
        FleetTrainConfig(num_envs=0).validate()
    with pytest.raises(ValueError, match="ranges.sensors"):
        FleetTrainConfig(ranges=WorldRanges(sensors=(50, 10))).validate()


def test_fleet_train_run_continues_a_checkpoint_with_ppo(trained, tmp_path):
    from training.fleet_train import run

    _, _, path = trained
    rows = []
    sets = [
        "num_envs=2",
        "imitation_iters=2",
        "ppo_iters=1",
        "epochs=1",
        "embed=16",
        "lstm_hidden=16",
        "ranges.uavs=[2,3]",
        "ranges.sensors=[30,34]",
        "ranges.area_radius_m=[450.0,500.0]",
    ]
    run(make_scenario(), sets, tmp_path / "run", seed=1, log=rows.append, init=path)
    assert [r["phase"] for r in rows] == ["ppo"]
    assert (tmp_path / "run" / "checkpoint.pt").exists() and (tmp_path / "run" / "log.jsonl").exists()
    with pytest.raises(ValueError, match="actor sizes"):
        run(make_scenario(), ["embed=32"], tmp_path / "run2", init=path)


def test_fleet_train_run_goes_on_imitating_a_checkpoint_on_wider_ranges(trained, tmp_path):
    from training.fleet_train import run

    _, _, path = trained  # 3 iterations: 2 imitation, 1 PPO
    rows = []
    sets = [
        "num_envs=2",
        "imitation_iters=5",
        "ppo_iters=0",
        "embed=16",
        "lstm_hidden=16",
        "ranges.uavs=[4,5]",
        "ranges.sensors=[30,34]",
        "ranges.area_radius_m=[450.0,500.0]",
    ]
    run(make_scenario(), sets, tmp_path / "run", seed=1, log=rows.append, init=path, init_phase="imitation")
    assert [(r["iteration"], r["phase"]) for r in rows] == [(3, "imitation"), (4, "imitation")]
    assert all(4 <= r["uavs"] <= 5 for r in rows)  # the new ranges
    assert json.loads((tmp_path / "run" / "config.json").read_text())["init_phase"] == "imitation"
    with pytest.raises(ValueError, match="already at iteration 3; --init-phase imitation needs imitation_iters above it"):
        run(make_scenario(), sets[:1] + ["imitation_iters=3"] + sets[2:], tmp_path / "run2", init=path, init_phase="imitation")
    with pytest.raises(ValueError, match="--init-phase 'dagger'"):
        run(make_scenario(), sets, tmp_path / "run3", init=path, init_phase="dagger")
