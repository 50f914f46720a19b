"""The batched env as a PettingZoo Parallel env (one copy, one agent per UAV), for outside MARL code.

    from world_model.pettingzoo import parallel_env
    env = parallel_env(scenario="scenarios/paper.toml", uav__count=3)     # --set uav.count=3
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(
            {a: env.action_space(a).sample() for a in env.agents})

It is `BatchedEnv` with B = 1, not a second model: the same seed and actions give the same
observations (the paper's local observation, `world_model.observation`), rewards (eq. 20) and
global state (`state()`, for centralised critics) as `BatchedEnv.reset(seed)` and `step`. Agents
are "uav_0" ... in the scenario's order; one whose battery is empty or that an event took out of
the mission terminates, and the episode's last slot truncates the rest. `env()` is the AEC form,
by PettingZoo's own conversion. Needs the `marl` extra (pettingzoo, gymnasium); nothing on the
flight side imports it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from .env import BatchedEnv, StepResult
from .scenario import DEFAULT_SCENARIO, Scenario, as_scenario

RENDER_PX = 320
"""Side of the rendered frame, pixels."""


def _override(key: str, value) -> str:
    """A keyword override (`uav__count=3` or, through `**{"uav.count": 3}`, a dotted key) as a
    `--set` string with a TOML literal."""
    literal = json.dumps(value) if not isinstance(value, bool) else str(value).lower()
    return f"{key.replace('__', '.')}={literal}"


class LbdsilParallelEnv(ParallelEnv):
    """One world of the scenario; see the module docstring."""

    metadata: ClassVar[dict] = {"name": "lbdsil_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, scenario: Scenario | str | Path = DEFAULT_SCENARIO, render_mode: str | None = None, **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}: choose None or 'rgb_array'")
        sc = as_scenario(scenario, [_override(k, v) for k, v in overrides.items()])
        self.scenario, self.render_mode = sc, render_mode
        self.batched = BatchedEnv(sc, 1)
        self.possible_agents = [f"uav_{u}" for u in range(self.batched.n_uav)]
        self._indices = {a: u for u, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._obs_space = spaces.Box(-np.inf, np.inf, (self.batched.obs_dim,), np.float32)
        self._act_space = spaces.Discrete(self.batched.n_actions)
        self.state_space = spaces.Box(-np.inf, np.inf, (self.batched.state_dim,), np.float32)
        self._rng = np.random.default_rng()
        self._res: StepResult | None = None

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        """`BatchedEnv.reset(seed)`; without a seed the next one of a generator seeded by the last."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        else:
            seed = int(self._rng.integers(2**31))
        self._res = self.batched.reset(int(seed))
        self.agents = list(self.possible_agents)
        return self._observations(), {a: self._info(a) for a in self.agents}

    def step(self, actions: dict):
        if self._res is None or not self.agents:
            raise RuntimeError("call reset() before step() (the episode is over)")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions for agents that are not acting: {sorted(unknown)}")
        moves = np.zeros((1, self.batched.n_uav), dtype=np.int64)  # the env ignores a UAV no longer flying
        for a, act in actions.items():
            if not self._act_space.contains(np.int64(act)):
                raise ValueError(f"{a}: action {act!r} is not in {self._act_space}")
            moves[0, self._indices[a]] = int(act)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing}")
        acting = list(self.agents)
        self._res = res = self.batched.step(moves)
        obs = self._observations(acting)
        rewards = {a: float(res.reward[0, self._index(a)]) for a in acting}
        done = bool(res.done[0])
        gone = {a: not bool(res.alive[0, self._index(a)]) for a in acting}
        terminations = {a: gone[a] for a in acting}
        truncations = {a: done and not gone[a] for a in acting}
        infos = {a: self._info(a) for a in acting}
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        if self._res is None:
            raise RuntimeError("call reset() before state()")
        return self._res.state[0].copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode is None or self._res is None:
            return None
        return render_rgb(self.batched)

    def close(self) -> None:
        pass

    def _index(self, agent: str) -> int:
        return self._indices[agent]

    def _observations(self, agents: list[str] | None = None) -> dict:
        obs = self._res.obs[0]
        return {a: obs[self._index(a)].copy() for a in (self.agents if agents is None else agents)}

    def _info(self, agent: str) -> dict:
        info, u = self._res.info, self._index(agent)
        return {
            "slot": int(info["slot"][0]),
            "energy_j": float(info["energy_j"][0, u]),
            "peak_aoi_s": float(info["peak_aoi_s"][0]),
            "mean_aoi_s": float(info["mean_aoi_s"][0]),
            "lost": bool(info["lost"][0, u]),
        }


def parallel_env(
    scenario: Scenario | str | Path = DEFAULT_SCENARIO, render_mode: str | None = None, **overrides
) -> LbdsilParallelEnv:
    """The Parallel env of `scenario` (a TOML file, default the paper's, or a Scenario) with
    `--set`-style overrides as keywords: `uav__count=3` or `**{"laser.efficiency": 0.1}`."""
    return LbdsilParallelEnv(scenario, render_mode, **overrides)


def env(scenario: Scenario | str | Path = DEFAULT_SCENARIO, render_mode: str | None = None, **overrides):
    """The AEC form (PettingZoo's `parallel_to_aec` of `parallel_env`)."""
    return parallel_to_aec(parallel_env(scenario, render_mode, **overrides))


def render_rgb(batched: BatchedEnv, px: int = RENDER_PX) -> np.ndarray:
    """(px, px, 3) uint8 frame of env copy 0: the flight area, each LBD site with its charging
    radius, the sensors from green (fresh) to red (as old as the episode), the UAVs in blue
    (black once down)."""
    sc, w = batched.scenario, batched.world
    c, R = np.asarray(sc.area.center_m, dtype=np.float64), sc.area.radius_m
    img = np.full((px, px, 3), 255, dtype=np.uint8)
    yy, xx = np.mgrid[0:px, 0:px]
    # pixel centres in metres (north up)
    ex = c[0] + (xx + 0.5 - px / 2) * (2 * R / px)
    ny = c[1] - (yy + 0.5 - px / 2) * (2 * R / px)
    r = np.hypot(ex - c[0], ny - c[1])
    img[r > R] = (235, 235, 235)
    ring = 2 * R / px
    for site in batched.model.site_pos_m[:, :2]:
        d = np.hypot(ex - site[0], ny - site[1])
        img[d <= sc.laser.charging_radius_m] = (220, 245, 220)
        img[np.abs(d - sc.laser.charging_radius_m) <= ring] = (90, 170, 90)
        img[d <= 3 * ring] = (20, 110, 20)
    img[np.abs(r - R) <= ring] = (120, 120, 120)

    def dot(xy, half: int, colour) -> None:
        col = int((xy[0] - c[0]) / (2 * R) * px + px / 2)
        row = int(px / 2 - (xy[1] - c[1]) / (2 * R) * px)
        img[max(row - half, 0) : row + half + 1, max(col - half, 0) : col + half + 1] = colour

    horizon_s = sc.time.episode_slots * sc.time.slot_s
    for xy, age in zip(w.sensor_pos_m[0], w.sensor_age_s[0], strict=True):
        f = float(np.clip(age / horizon_s, 0.0, 1.0))
        dot(xy, 2, (int(40 + 215 * f), int(180 * (1 - f)), 40))
    for xy, alive in zip(w.uav_pos_m[0], w.uav_alive[0], strict=True):
        dot(xy, 3, (30, 60, 230) if alive else (0, 0, 0))
    return img
