"""A Gymnasium view of the intersection: fixed vehicle slots, one Box action of accelerations.

Registered as `ENV_ID` when this module is imported (`gymnasium.make("sumo_bridge.gym_env:" + ENV_ID)`
imports it first); `env_spec` gives the spec of one setting with plain-data kwargs, which is what an
exported dataset records (`intersect export`) and `gymnasium.make` rebuilds. libsumo runs one
simulation per process: several environments need `gymnasium.vector.AsyncVectorEnv` (context "spawn").
"""
from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.scenarios import ScenarioConfig, sample_scenario
from sumo_bridge.types import Observation

ARENA_M = 150.0
"""Bound on |x| and |y| of every position in the nets [m]."""


ENV_ID = "intersect/Intersection-v0"


def _from_plain(cls: type, data: Any) -> Any:
    """A config dataclass from `dataclasses.asdict` output (nested ones included); others as they are."""
    if not isinstance(data, dict):
        return data
    kinds = {f.name: f.default_factory for f in dataclasses.fields(cls) if f.default_factory is not dataclasses.MISSING}
    return cls(**{k: _from_plain(kinds[k], v) if k in kinds and dataclasses.is_dataclass(kinds[k]) else v
                  for k, v in data.items()})


class IntersectionGymEnv(gym.Env):
    """Observation (slots, 7): the 6 state columns plus status (0 waiting, 1 driving, 2 left). The
    configs may be given as dataclasses or as their `dataclasses.asdict` form (from a spec)."""

    metadata = {"render_modes": []}

    def __init__(self, env_cfg: EnvConfig | dict = EnvConfig(), scenario_cfg: ScenarioConfig | dict = ScenarioConfig(),
                 junction_type: str = "priority") -> None:
        env_cfg, scenario_cfg = _from_plain(EnvConfig, env_cfg), _from_plain(ScenarioConfig, scenario_cfg)
        self.env = IntersectionEnv(env_cfg, junction_type)
        self.scenario_cfg = scenario_cfg
        self.observation_space, self.action_space = spaces(env_cfg, scenario_cfg)

    def _to_array(self, obs: Observation) -> np.ndarray:
        return observation_array(obs.state, obs.status, self.observation_space)

    def _check_current(self) -> None:
        if not self.env.session.is_current:
            raise RuntimeError("another intersection simulation has replaced this environment's in this process "
                               "(libsumo runs one per process); for several environments use "
                               "gymnasium.vector.AsyncVectorEnv, which gives each its own process")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._check_current()
        super().reset(seed=seed)
        scenario = sample_scenario(self.env.cfg.network, self.scenario_cfg, self.np_random)
        obs = self.env.reset(scenario, drive=True)
        return self._to_array(obs), {"time_s": obs.time_s}

    def step(self, action: np.ndarray):
        self._check_current()
        action = np.asarray(action, dtype=float)
        if action.shape != self.action_space.shape or not np.isfinite(action).all():
            raise ValueError(f"action must be {self.action_space.shape[0]} finite accelerations, got {action!r}")
        result = self.env.step(action)
        info = {"time_s": result.obs.time_s, "collided": result.collided}
        return self._to_array(result.obs), float(result.reward), result.terminated, result.truncated, info

    def close(self) -> None:
        self.env.close()


def spaces(env_cfg: EnvConfig, scenario_cfg: ScenarioConfig) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """Observation space (slots, 7) and action space (slots,) of a setting."""
    n, lim, vmax = scenario_cfg.n_vehicles, env_cfg.accel_limit_mps2, env_cfg.v_max_mps
    low = np.array([-ARENA_M, -ARENA_M, 0.0, -np.pi, -ARENA_M, -ARENA_M, 0.0], dtype=np.float32)
    high = np.array([ARENA_M, ARENA_M, vmax, np.pi, ARENA_M, ARENA_M, 2.0], dtype=np.float32)
    observation = gym.spaces.Box(np.tile(low, (n, 1)), np.tile(high, (n, 1)), dtype=np.float32)
    return observation, gym.spaces.Box(-lim, lim, shape=(n,), dtype=np.float32)


def observation_array(states: np.ndarray, status: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    """(..., slots, 7) observations of this wrapper from (..., slots, 6) states and (..., slots) status."""
    arr = np.concatenate([states, status[..., None]], axis=-1).astype(np.float32)
    return np.clip(arr, space.low, space.high)


def env_spec(env_cfg: EnvConfig, scenario_cfg: ScenarioConfig) -> gym.envs.registration.EnvSpec:
    """The registered wrapper's spec for this setting, its kwargs plain data (JSON, for datasets)."""
    kwargs = {"env_cfg": dataclasses.asdict(env_cfg), "scenario_cfg": dataclasses.asdict(scenario_cfg)}
    return dataclasses.replace(gym.spec(ENV_ID), kwargs=kwargs)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="sumo_bridge.gym_env:IntersectionGymEnv")
