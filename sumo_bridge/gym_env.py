"""A Gymnasium view of the intersection: fixed vehicle slots, one Box action of accelerations."""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.scenarios import ScenarioConfig, sample_scenario
from sumo_bridge.types import Observation

ARENA_M = 150.0
"""Bound on |x| and |y| of every position in the nets [m]."""


class IntersectionGymEnv(gym.Env):
    """Observation (slots, 7): the 6 state columns plus status (0 waiting, 1 driving, 2 left)."""

    metadata = {"render_modes": []}

    def __init__(self, env_cfg: EnvConfig = EnvConfig(), scenario_cfg: ScenarioConfig = ScenarioConfig(),
                 junction_type: str = "priority") -> None:
        self.env = IntersectionEnv(env_cfg, junction_type)
        self.scenario_cfg = scenario_cfg
        n, lim, vmax = scenario_cfg.n_vehicles, env_cfg.accel_limit_mps2, env_cfg.v_max_mps
        self.action_space = gym.spaces.Box(-lim, lim, shape=(n,), dtype=np.float32)
        low = np.array([-ARENA_M, -ARENA_M, 0.0, -np.pi, -ARENA_M, -ARENA_M, 0.0], dtype=np.float32)
        high = np.array([ARENA_M, ARENA_M, vmax, np.pi, ARENA_M, ARENA_M, 2.0], dtype=np.float32)
        self.observation_space = gym.spaces.Box(np.tile(low, (n, 1)), np.tile(high, (n, 1)), dtype=np.float32)

    def _to_array(self, obs: Observation) -> np.ndarray:
        arr = np.column_stack([obs.state, obs.status]).astype(np.float32)
        return np.clip(arr, self.observation_space.low, self.observation_space.high)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        scenario = sample_scenario(self.env.cfg.network, self.scenario_cfg, self.np_random)
        obs = self.env.reset(scenario, drive=True)
        return self._to_array(obs), {"time_s": obs.time_s}

    def step(self, action: np.ndarray):
        result = self.env.step(np.asarray(action, dtype=float))
        info = {"time_s": result.obs.time_s, "collided": result.collided}
        return self._to_array(result.obs), float(result.reward), result.terminated, result.truncated, info

    def close(self) -> None:
        self.env.close()
