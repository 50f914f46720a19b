"""The fleet policy: target-level MAPPO-TM with an entity encoder, warm-started by imitation.

- `FleetPolicy` flies any chooser (the network or `fleet_brain.teacher.TourTeacher`) through the shared
  `fleet_brain.driver.FleetDriver`, so `evaluate` scores it like every other controller.
- `NetChooser` runs the `FleetActor` at the decisions only; with `record` it keeps, per UAV, the
  sequence of decisions (tokens, allowed targets, action, log-probability, slot, teacher label)
  and the team reward between them: the semi-MDP the learner trains on.
- `rollout` flies one batch of episodes and returns those sequences, padded to (N, K, ...).
"""

from __future__ import annotations

import numpy as np
import torch

from evaluation.fleet_policy import FleetPolicy
from fleet_brain.driver import FleetDriver
from fleet_brain.targets import TargetConfig
from world_model import BatchedEnv, StepResult

from .fleet_net import FleetActor

TOKEN_KEYS = ("own", "sensors", "sensor_mask", "mates", "mate_mask")


class NetChooser:
    """The actor as a chooser; memory per UAV, updated at that UAV's decisions only."""

    def __init__(
        self,
        actor: FleetActor,
        deterministic: bool = True,
        seed: int = 0,
        teacher=None,
        record: bool = False,
        teacher_acts: float = 0.0,
    ):
        self.actor, self.deterministic = actor, deterministic
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.teacher, self.record, self.teacher_acts = teacher, record, teacher_acts

    def reset(self, driver: FleetDriver) -> None:
        n = driver.B * driver.U
        self.h, self.c = self.actor.initial_state(n)
        self.events: list[dict] = []
        if self.teacher is not None:
            self.teacher.reset(driver)

    @torch.no_grad()
    def choose(self, driver: FleetDriver, tokens: dict, allowed: np.ndarray, decide: np.ndarray) -> np.ndarray:
        B, U = decide.shape
        rows = np.flatnonzero(decide.reshape(-1))
        flat = {k: torch.from_numpy(np.ascontiguousarray(v.reshape((B * U,) + v.shape[2:])[rows])) for k, v in tokens.items()}
        allow = torch.from_numpy(allowed.reshape(B * U, -1)[rows])
        logits, h, c = self.actor(
            flat["own"], flat["sensors"], flat["sensor_mask"], flat["mates"], flat["mate_mask"], allow, self.h[rows], self.c[rows]
        )
        h_before = self.h[rows]
        self.h[rows], self.c[rows] = h, c
        if self.deterministic:
            act = logits.argmax(-1)
        else:
            act = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(-1)
        label = None
        if self.teacher is not None:
            label = self.teacher.choose(driver, tokens, allowed, decide).reshape(-1)[rows]
            if self.teacher_acts > 0:
                use = torch.from_numpy(self.rng.random(len(rows)) < self.teacher_acts)
                act = torch.where(use, torch.from_numpy(label), act)
        if self.record:
            logp = torch.log_softmax(logits, -1).gather(1, act[:, None]).squeeze(1)
            self.events.append(
                {
                    "rows": rows,
                    "slot": int(driver.current_slot),
                    **{k: v for k, v in flat.items()},
                    "allowed": allow,
                    "action": act,
                    "logp": logp,
                    "h": h_before,
                    "label": None if label is None else torch.from_numpy(label),
                }
            )
        out = np.zeros(B * U, dtype=np.int64)
        out[rows] = act.numpy()
        return out.reshape(B, U)


def slot_reward(
    prev_peak_s: np.ndarray,
    res: StepResult,
    peak_scale_s: float = 30.0,
    mean_scale_s: float = 3000.0,
    death_penalty: float = 10.0,
) -> np.ndarray:
    """(B,) team reward of one slot: the rise of the peak AoI (its sum is -peak / scale), a small
    mean-age term for a dense signal, and a penalty per UAV lost."""
    info = res.info
    return (
        -(info["peak_aoi_s"] - prev_peak_s) / peak_scale_s
        - info["mean_aoi_s"] / mean_scale_s
        - death_penalty * info["died"].sum(axis=1)
    )


def rollout(
    env: BatchedEnv, policy: FleetPolicy, seed: int, start_pos_m: np.ndarray | None = None, gamma: float = 0.99
) -> tuple[dict, list]:
    """One episode in each env with a recording `NetChooser`; returns (sequences, episode stats).

    sequences: per UAV (N = B U rows) the K decisions, padded: tokens (N,K,...), allowed (N,K,S+1),
    action, logp, label (N,K), valid (N,K), reward (N,K) discounted team reward from this decision
    to the next, discount (N,K) gamma^(slots to the next decision), 0 after the last."""
    from evaluation.evaluate import EpisodeTracker

    ch = policy.chooser
    res = env.reset(seed, start_pos_m)
    policy.reset(env)
    tracker = EpisodeTracker(env.num_envs)
    rewards = []
    while not res.done.all():
        prev = res.info["peak_aoi_s"]
        res = env.step(policy.act(env, res))
        tracker.add(res)
        rewards.append(slot_reward(prev, res))
    T = len(rewards)
    r = np.stack(rewards, axis=1)  # (B, T)
    B, U = env.num_envs, env.n_uav
    # discounted reward-to-go per env: G[t] = sum_{t' >= t} gamma^(t'-t) r[t']
    G = np.zeros((B, T + 1))
    for t in range(T - 1, -1, -1):
        G[:, t] = r[:, t] + gamma * G[:, t + 1]
    per_row: list[list[tuple[int, int]]] = [[] for _ in range(B * U)]
    for i, ev in enumerate(ch.events):
        for j, row in enumerate(ev["rows"]):
            per_row[row].append((i, j))
    K = max(1, max(len(p) for p in per_row))
    N = B * U
    ev0 = ch.events[0]
    out = {k: torch.zeros((N, K) + tuple(ev0[k].shape[1:]), dtype=ev0[k].dtype) for k in TOKEN_KEYS + ("allowed", "h")}
    for k in ("action", "label"):
        out[k] = torch.zeros((N, K), dtype=torch.int64)
    out["logp"] = torch.zeros((N, K))
    valid = torch.zeros((N, K), dtype=torch.bool)
    reward = torch.zeros((N, K))
    disc = torch.zeros((N, K))
    for row, items in enumerate(per_row):
        b = row // U
        slots = [ch.events[i]["slot"] for i, _ in items] + [T]
        for k, (i, j) in enumerate(items):
            ev = ch.events[i]
            for key in TOKEN_KEYS + ("allowed", "h", "action", "logp"):
                out[key][row, k] = ev[key][j]
            if ev["label"] is not None:
                out["label"][row, k] = ev["label"][j]
            t0, t1 = slots[k], slots[k + 1]
            reward[row, k] = float(G[b, t0] - gamma ** (t1 - t0) * G[b, t1])
            disc[row, k] = gamma ** (t1 - t0) if t1 < T else 0.0
            valid[row, k] = True
    out.update(valid=valid, reward=reward, discount=disc)
    return out, tracker.finish(env, res)


def read_fleet_checkpoint(path) -> dict | None:
    """The payload of a fleet checkpoint, None if `path` is some other file; read with
    `weights_only=True`, so a crafted file cannot run code."""
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        return None
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # not a plain-tensor file (an older learner checkpoint) or unreadable
        return None
    return payload if isinstance(payload, dict) and payload.get("kind") == "fleet" else None


def fleet_policy_from_checkpoint(payload: dict, scenario, name: str, deterministic: bool = True) -> FleetPolicy:
    """The checkpoint's actor flying `scenario`, refused (ValueError naming the field) when the
    scenario lies outside the ranges it was trained for."""
    from fleet_brain.ranges import WorldRanges
    from world_model.entities import ENTITY_LAYOUT_VERSION

    if payload.get("entity_layout") != ENTITY_LAYOUT_VERSION:
        raise ValueError(f"{name}: entity layout {payload.get('entity_layout')} but this build reads {ENTITY_LAYOUT_VERSION}")
    WorldRanges.from_dict(payload["ranges"]).check(scenario, what=name)
    spec = payload["actor_spec"]
    actor = FleetActor(int(spec["embed"]), int(spec["lstm_hidden"]))
    actor.load_state_dict(payload["actor"])
    actor.eval()
    return FleetPolicy(NetChooser(actor, deterministic=deterministic), name=name, cfg=TargetConfig.from_dict(payload["targets"]))
