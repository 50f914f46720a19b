"""Training of the fleet policy: imitation of the tour teacher (DAgger), then semi-MDP PPO.

Every iteration draws a world from `WorldRanges` (fleet size, sensor count, area radius, eta_le,
start positions, a fresh layout per episode), so the one network learns all of them. PPO runs
over the UAVs' decision sequences: the reward of a decision is the team reward until the UAV's
next decision, discounted per slot, and the bootstrap is discounted by gamma^(slots elapsed).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from evaluation.fleet_policy import FleetPolicy
from fleet_brain.ranges import WorldRanges
from fleet_brain.targets import TargetConfig
from fleet_brain.teacher import TourTeacher
from world_model import BatchedEnv, Scenario
from world_model.entities import ENTITY_LAYOUT_VERSION
from world_model.scenario import ring_start_positions

from .fleet_net import FleetActor, FleetCritic
from .fleet_rollout import TOKEN_KEYS, NetChooser, rollout
from .ppo import clipped_surrogate, gae


def sample_world(base: Scenario, ranges: WorldRanges, rng: np.random.Generator) -> tuple[Scenario, float, bool]:
    """A scenario drawn from the ranges, its observation noise and whether starts are spread."""
    if ranges.log_uavs:
        lo, hi = ranges.uavs
        U = min(hi, int(np.exp(rng.uniform(np.log(lo), np.log(hi + 1)))))
    else:
        U = int(rng.integers(ranges.uavs[0], ranges.uavs[1] + 1))
    S = int(rng.integers(ranges.sensors[0], ranges.sensors[1] + 1))
    R = float(rng.uniform(*ranges.area_radius_m))
    ratio = base.laser.charging_radius_m / base.area.radius_m
    starts = ring_start_positions(U, base.uav.min_separation_m, base.area.center_m)
    sc = dataclasses.replace(
        base,
        area=dataclasses.replace(base.area, radius_m=R),
        uav=dataclasses.replace(base.uav, count=U, start_positions_m=starts),
        sensors=dataclasses.replace(
            base.sensors, count=S, layout="per_episode", positions_m=[], faulty_ids=[], faulty_from_slot=[]
        ),
        laser=dataclasses.replace(
            base.laser,
            efficiency=float(rng.uniform(*ranges.eta_le)),
            charging_radius_m=ratio * R,
            count=max(base.laser.count, math.ceil(ranges.beams_per_uav * U)),
        ),
        observation=dataclasses.replace(
            base.observation,
            max_sensors=min(base.observation.max_sensors, S),
            stale_sensors=min(base.observation.stale_sensors, S),
        ),
    )
    return sc.validate(), float(rng.uniform(*ranges.position_noise_m)), bool(rng.random() < ranges.spread_fraction)


def spread_starts(sc: Scenario, num_envs: int, rng: np.random.Generator) -> np.ndarray:
    """(B, U, 2) start positions uniform in the area, at least 2 m apart."""
    U, R = sc.uav.count, sc.area.radius_m * 0.95
    r = R * np.sqrt(rng.random((num_envs, U)))
    a = rng.uniform(0, 2 * np.pi, (num_envs, U))
    pos = np.stack([r * np.cos(a), r * np.sin(a)], -1) + np.asarray(sc.area.center_m)
    return pos + np.arange(U)[None, :, None] * 2.0 * np.array([1.0, 0.0])


@dataclass(frozen=True)
class FleetTrainConfig:
    num_envs: int = 16
    """Episodes per iteration (one world drawn per iteration)."""
    imitation_iters: int = 60
    """DAgger iterations before PPO (0: PPO from scratch)."""
    teacher_acts_start: float = 1.0
    """Imitation: share of decisions flown by the teacher in the first iteration, falling to 0."""
    imitation_buffer: int = 8
    """Imitation (DAgger) trains on the newest episode batch and up to this many earlier ones."""
    ppo_iters: int = 0
    """PPO iterations after imitation."""
    lr_actor: float = 3e-4
    """Adam learning rate of the actor during imitation."""
    lr_actor_ppo: float = 1e-4
    """Adam learning rate of the actor during PPO (a fine-tune of the imitated actor)."""
    lr_critic: float = 1e-3
    gamma: float = 0.99
    """Discount per slot (a decision k slots long discounts its bootstrap by gamma^k)."""
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 3
    """Passes over each batch per iteration (imitation: the new batch and two earlier ones)."""
    minibatches: int = 4
    entropy: float = 0.003
    imitation_weight: float = 0.0
    """PPO: weight of the teacher's cross-entropy kept as a regulariser."""
    embed: int = 64
    lstm_hidden: int = 128
    ranges: WorldRanges = field(default_factory=WorldRanges)
    targets: TargetConfig = field(default_factory=TargetConfig)

    def validate(self) -> FleetTrainConfig:
        if self.num_envs < 1:
            raise ValueError(f"fleet.num_envs = {self.num_envs}: must be >= 1")
        if self.imitation_iters < 0 or self.ppo_iters < 0:
            raise ValueError("fleet.imitation_iters and fleet.ppo_iters must be >= 0")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ValueError(f"fleet.gamma = {self.gamma}, gae_lambda = {self.gae_lambda}: must lie in (0, 1]")
        if not 0 <= self.teacher_acts_start <= 1:
            raise ValueError(f"fleet.teacher_acts_start = {self.teacher_acts_start}: must lie in [0, 1]")
        self.ranges.validate()
        self.targets.validate()
        return self


FLEET_CHECKPOINT_FORMAT = 1


def _targets_dict(cfg: TargetConfig) -> dict:
    return dataclasses.asdict(cfg)


def _replay(actor: FleetActor, seq: dict, idx: torch.Tensor):
    """Re-run the actor over whole decision sequences idx -> logits (n, K, S+1), h before each step."""
    n, K = len(idx), seq["valid"].shape[1]
    h, c = actor.initial_state(n)
    out, hs = [], []
    for k in range(K):
        hs.append(h)
        logits, h2, c2 = actor(*(seq[key][idx, k] for key in TOKEN_KEYS), seq["allowed"][idx, k], h, c)
        v = seq["valid"][idx, k][:, None]
        h, c = torch.where(v, h2, h), torch.where(v, c2, c)
        out.append(logits)
    return torch.stack(out, 1), torch.stack(hs, 1)


class FleetTrainer:
    def __init__(self, base: Scenario, cfg: FleetTrainConfig, seed: int = 0):
        self.base, self.cfg, self.seed = base, cfg.validate(), seed
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor = FleetActor(cfg.embed, cfg.lstm_hidden)
        self.critic = FleetCritic(cfg.embed, cfg.lstm_hidden)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor, eps=1e-5)
        self.opt_c = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr_critic, eps=1e-5)
        self.iteration = 0
        self.env_steps = 0
        self.decisions = 0
        self.log: list[dict] = []
        self.buffer: list[dict] = []  # recent imitation batches (DAgger)

    def _episode(self, teacher_acts: float, deterministic: bool):
        sc, noise, spread = sample_world(self.base, self.cfg.ranges, self.rng)
        env = BatchedEnv(sc, self.cfg.num_envs)
        starts = spread_starts(sc, self.cfg.num_envs, self.rng) if spread else None
        chooser = NetChooser(
            self.actor,
            deterministic=deterministic,
            seed=int(self.rng.integers(1 << 30)),
            teacher=TourTeacher(),
            record=True,
            teacher_acts=teacher_acts,
        )
        pol = FleetPolicy(chooser, cfg=self.cfg.targets, position_noise_m=noise, seed=int(self.rng.integers(1 << 30)))
        seq, stats = rollout(env, pol, seed=int(self.rng.integers(1 << 30)), start_pos_m=starts, gamma=self.cfg.gamma)
        self.env_steps += env.num_envs * sc.time.episode_slots
        self.decisions += int(seq["valid"].sum())
        return sc, seq, stats

    def imitation_step(self) -> dict:
        cfg = self.cfg
        frac = 1.0 - self.iteration / max(cfg.imitation_iters - 1, 1)
        sc, seq, stats = self._episode(cfg.teacher_acts_start * max(frac, 0.0), deterministic=False)
        N = seq["valid"].shape[0]
        with torch.no_grad():  # agreement with the teacher on the new batch, before learning from it
            logits, _ = _replay(self.actor, seq, torch.arange(N))
            v = seq["valid"]
            acc = float((logits[v].argmax(-1) == seq["label"][v]).float().mean())
        self.buffer = (self.buffer + [seq])[-cfg.imitation_buffer :]
        losses = []
        for _ in range(cfg.epochs):
            for data in [seq] + [self.buffer[i] for i in self.rng.permutation(len(self.buffer) - 1)[:2]]:
                for mb in torch.randperm(data["valid"].shape[0]).chunk(cfg.minibatches):
                    logits, _ = _replay(self.actor, data, mb)
                    v = data["valid"][mb]
                    ce = torch.nn.functional.cross_entropy(logits[v], data["label"][mb][v])
                    self.opt_a.zero_grad()
                    ce.backward()
                    torch.nn.utils.clip_grad_norm_(self.actor.parameters(), 1.0)
                    self.opt_a.step()
                    losses.append(float(ce.detach()))
        return self._log("imitation", sc, stats, {"ce": float(np.mean(losses)), "accuracy": acc})

    def ppo_step(self) -> dict:
        cfg = self.cfg
        for g in self.opt_a.param_groups:
            g["lr"] = cfg.lr_actor_ppo
        sc, seq, stats = self._episode(0.0, deterministic=False)
        N, K = seq["valid"].shape
        valid = seq["valid"]
        with torch.no_grad():
            values = (
                torch.stack([self.critic(*(seq[key][:, k] for key in TOKEN_KEYS), seq["h"][:, k]) for k in range(K)], 1) * valid
            )
        # decisions are the steps (axis 1): each bootstraps from the next one, discounted by
        # gamma^(slots it took); no bootstrap past a UAV's last decision
        after = torch.cat([valid[:, 1:], torch.zeros(N, 1, dtype=torch.bool)], 1)
        nxt = torch.where(after, torch.cat([values[:, 1:], torch.zeros(N, 1)], 1), torch.zeros(N, K))
        d = seq["discount"]
        adv = gae(seq["reward"].T, values.T, nxt.T, d.T, (d * cfg.gae_lambda * (d > 0)).T).T * valid
        ret = adv + values
        a_valid = adv[valid]
        adv = (adv - a_valid.mean()) / (a_valid.std() + 1e-8)
        out = {"pg": [], "vf": [], "ent": [], "kl": []}
        for _ in range(cfg.epochs):
            for mb in torch.randperm(N).chunk(cfg.minibatches):
                logits, hs = _replay(self.actor, seq, mb)
                v = valid[mb]
                logp_all = torch.log_softmax(logits, -1)
                logp = logp_all.gather(-1, seq["action"][mb][..., None]).squeeze(-1)
                ratio = torch.exp(logp - seq["logp"][mb])
                a = adv[mb]
                pg = -clipped_surrogate(ratio, a, cfg.clip)[v].mean()
                p = logp_all.exp()
                ent = -(torch.where(p > 0, p * logp_all, torch.zeros_like(p))).sum(-1)[v].mean()
                loss = pg - cfg.entropy * ent
                if cfg.imitation_weight > 0:
                    loss = loss + cfg.imitation_weight * torch.nn.functional.cross_entropy(logits[v], seq["label"][mb][v])
                self.opt_a.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.actor.parameters(), 0.5)
                self.opt_a.step()
                vals = torch.stack(
                    [self.critic(*(seq[key][mb, k] for key in TOKEN_KEYS), hs[:, k].detach()) for k in range(K)], 1
                )
                vf = ((vals - ret[mb]) ** 2)[v].mean()
                self.opt_c.zero_grad()
                vf.backward()
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), 0.5)
                self.opt_c.step()
                out["pg"].append(float(pg.detach()))
                out["vf"].append(float(vf.detach()))
                out["ent"].append(float(ent.detach()))
                out["kl"].append(float((seq["logp"][mb] - logp.detach())[v].mean()))
        w = self.critic.weights.detach()
        return self._log(
            "ppo", sc, stats, {k: float(np.mean(x)) for k, x in out.items()} | {"w_local": float(w[0]), "w_global": float(w[1])}
        )

    def _log(self, phase: str, sc: Scenario, stats, extra: dict) -> dict:
        row = {
            "iteration": self.iteration,
            "phase": phase,
            "uavs": sc.uav.count,
            "sensors": sc.sensors.count,
            "area_radius_m": round(sc.area.radius_m, 1),
            "eta_le": round(sc.laser.efficiency, 3),
            "peak_aoi_s": float(np.mean([s.peak_aoi_s for s in stats])),
            "dead_uavs": int(sum(s.dead_uavs for s in stats)),
            "env_steps": self.env_steps,
            "decisions": self.decisions,
            **extra,
        }
        self.iteration += 1
        self.log.append(row)
        return row

    def checkpoint(self) -> dict:
        """Plain tensors and numbers only, so `torch.load(weights_only=True)` reads it."""
        return {
            "format": FLEET_CHECKPOINT_FORMAT,
            "kind": "fleet",
            "entity_layout": ENTITY_LAYOUT_VERSION,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_spec": {"embed": self.cfg.embed, "lstm_hidden": self.cfg.lstm_hidden},
            "ranges": self.cfg.ranges.to_dict(),
            "targets": _targets_dict(self.cfg.targets),
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "decisions": self.decisions,
            "seed": self.seed,
        }

    def load(self, payload: dict, skip_imitation: bool = True) -> None:
        """Continue from a fleet checkpoint's actor and critic (same sizes); with `skip_imitation`
        the next iteration is PPO."""
        self.actor.load_state_dict(payload["actor"])
        self.critic.load_state_dict(payload["critic"])
        self.env_steps = int(payload.get("env_steps", 0))
        self.decisions = int(payload.get("decisions", 0))
        self.iteration = self.cfg.imitation_iters if skip_imitation else int(payload.get("iteration", 0))

    def save(self, path) -> None:
        from pathlib import Path

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.checkpoint(), tmp)
        tmp.replace(path)

    def train(self, log=print, time_budget_s: float | None = None) -> None:
        start = time.perf_counter()
        total = self.cfg.imitation_iters + self.cfg.ppo_iters
        while self.iteration < total:
            if time_budget_s is not None and time.perf_counter() - start > time_budget_s:
                break
            row = self.imitation_step() if self.iteration < self.cfg.imitation_iters else self.ppo_step()
            row["wall_s"] = round(time.perf_counter() - start, 1)
            log(row)


def run(
    base: Scenario,
    overrides: list[str],
    out,
    seed: int = 0,
    time_budget_s: float | None = None,
    log=print,
    init=None,
    init_phase: str = "ppo",
) -> FleetTrainer:
    """`lbdsil fleet-train`: train into run directory `out` (log.jsonl, config.json, checkpoint.pt
    every 10 iterations and at the end, snapshots/itNNN.pt of every 10th iteration to evaluate the
    learning curve on held-out layouts). `init`: a fleet checkpoint to start from; `init_phase`
    "ppo" starts PPO from it (imitation is skipped), "imitation" goes on imitating from its
    iteration up to `imitation_iters` (e.g. on wider ranges), the teacher's share of the acting
    falling as it would have."""
    import json
    from pathlib import Path

    from world_model.scenario import apply_overrides, build_dataclass

    cfg = build_dataclass(FleetTrainConfig, apply_overrides({}, overrides), "fleet").validate()
    if init_phase not in ("ppo", "imitation"):
        raise ValueError(f"--init-phase {init_phase!r}: must be 'ppo' or 'imitation'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(
            {
                "seed": seed,
                "scenario": base.name,
                "overrides": list(overrides),
                "init": None if init is None else str(init),
                "init_phase": init_phase,
                "config": dataclasses.asdict(cfg),
            },
            indent=2,
        )
    )
    trainer = FleetTrainer(base, cfg, seed=seed)
    if init is not None:
        from .fleet_rollout import read_fleet_checkpoint

        payload = read_fleet_checkpoint(init)
        if payload is None:
            raise ValueError(f"--init {init}: not a fleet checkpoint")
        if payload["actor_spec"] != {"embed": cfg.embed, "lstm_hidden": cfg.lstm_hidden}:
            raise ValueError(
                f"--init {init}: actor sizes {payload['actor_spec']} differ from the config's "
                f"embed = {cfg.embed}, lstm_hidden = {cfg.lstm_hidden}"
            )
        if init_phase == "imitation" and int(payload.get("iteration", 0)) >= cfg.imitation_iters:
            raise ValueError(
                f"--init {init}: already at iteration {payload.get('iteration', 0)}; "
                f"--init-phase imitation needs imitation_iters above it (now {cfg.imitation_iters})"
            )
        trainer.load(payload, skip_imitation=init_phase == "ppo")
    with open(out / "log.jsonl", "a", buffering=1) as f:

        def write(row: dict) -> None:
            f.write(json.dumps(row) + "\n")
            if row["iteration"] % 10 == 9:
                trainer.save(out / "checkpoint.pt")
                trainer.save(out / "snapshots" / f"it{row['iteration'] + 1:03d}.pt")  # the learning curve
            log(row)

        trainer.train(log=write, time_budget_s=time_budget_s)
    trainer.save(out / "checkpoint.pt")
    return trainer
