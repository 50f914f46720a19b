"""The batched env as a TorchRL `EnvBase`: B worlds at once, batch-first, agents nested.

    from world_model.torchrl import LbdsilTorchRLEnv
    env = LbdsilTorchRLEnv("scenarios/paper.toml", num_envs=32, overrides=["uav.count=3"])
    td = env.rollout(600)          # td["next", "agents", "reward"]: (32, 600, 3, 1)

The keys follow TorchRL's multi-agent convention (as its VMAS wrapper): per UAV under "agents"
(`observation` (B, U, D), `action` (B, U) in 0..n_actions-1, `reward` (B, U, 1), `alive` (B, U)),
the global state (`state` (B, state_dim)) and done / terminated / truncated (B, 1) at the root.
Episodes have the scenario's fixed length, so every world ends in the same step (truncated: a
time limit, not a terminal state) and a reset starts them all. It is `BatchedEnv` itself, not a
copy: the same seed and actions give the same tensors as `BatchedEnv.reset(seed)` and `step`.
A UAV that is down keeps a zero reward and `alive` False (the env ignores its actions). Needs
torch and torchrl (the `marl` extra); nothing on the flight side imports it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .env import BatchedEnv, StepResult
from .scenario import DEFAULT_SCENARIO, Scenario, as_scenario


class LbdsilTorchRLEnv(EnvBase):
    """`num_envs` worlds of one scenario (a Scenario, or a TOML file with `--set`-style overrides)."""

    def __init__(
        self,
        scenario: Scenario | str | Path = DEFAULT_SCENARIO,
        num_envs: int = 1,
        overrides: list[str] | tuple[str, ...] = (),
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        sc = as_scenario(scenario, overrides)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.batched = BatchedEnv(sc, num_envs)
        self.scenario = sc
        B, U = num_envs, self.batched.n_uav
        self.observation_spec = Composite(
            agents=Composite(
                observation=Unbounded((B, U, self.batched.obs_dim), dtype=torch.float32, device=device),
                alive=Categorical(2, (B, U), dtype=torch.bool, device=device),
                shape=(B, U),
            ),
            state=Unbounded((B, self.batched.state_dim), dtype=torch.float32, device=device),
            shape=(B,),
        )
        self.action_spec = Composite(
            agents=Composite(action=Categorical(self.batched.n_actions, (B, U), dtype=torch.int64, device=device), shape=(B, U)),
            shape=(B,),
        )
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded((B, U, 1), dtype=torch.float32, device=device), shape=(B, U)), shape=(B,)
        )
        self.done_spec = Composite(
            {k: Categorical(2, (B, 1), dtype=torch.bool, device=device) for k in ("done", "terminated", "truncated")}, shape=(B,)
        )
        self._seed = int(seed)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)

    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        """Every world starts a new episode (they all end together); the next reset takes the next seed."""
        res = self.batched.reset(self._seed)
        self._seed += 1
        return self._out(res, done=False, reward=False)

    def _step(self, tensordict: TensorDict) -> TensorDict:
        action = tensordict.get(("agents", "action"))
        moves = action.detach().to("cpu").numpy().astype(np.int64)
        if moves.shape != (self.batched.num_envs, self.batched.n_uav):
            raise ValueError(
                f"('agents', 'action') has shape {tuple(moves.shape)}, expected ({self.batched.num_envs}, {self.batched.n_uav})"
            )
        if moves.min() < 0 or moves.max() >= self.batched.n_actions:
            raise ValueError(f"actions must lie in [0, {self.batched.n_actions})")
        return self._out(self.batched.step(moves), done=True, reward=True)

    def _out(self, res: StepResult, done: bool, reward: bool) -> TensorDict:
        B, U = self.batched.num_envs, self.batched.n_uav
        dev = self.device
        over = torch.as_tensor(np.asarray(res.done, dtype=bool).reshape(B, 1) & done, device=dev)
        agents = {
            "observation": torch.as_tensor(res.obs, dtype=torch.float32, device=dev),
            "alive": torch.as_tensor(res.alive, device=dev),
        }
        if reward:
            agents["reward"] = torch.as_tensor(res.reward, dtype=torch.float32, device=dev).reshape(B, U, 1)
        return TensorDict(
            {
                "agents": TensorDict(agents, batch_size=(B, U), device=dev),
                "state": torch.as_tensor(res.state, dtype=torch.float32, device=dev),
                "done": over,
                "terminated": torch.zeros_like(over),
                "truncated": over.clone(),
            },
            batch_size=(B,),
            device=dev,
        )
