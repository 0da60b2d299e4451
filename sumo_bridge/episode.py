"""Run one scenario with one controller and summarise it: the loop every tool of the suite shares."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sumo_bridge.env import IntersectionEnv
from sumo_bridge.scenarios import Scenario
from sumo_bridge.types import DRIVING, LEFT, WAITING, Controller, Observation, columns


@dataclass(frozen=True)
class EpisodeRecord:
    """Observations o_0..o_T, the accelerations a_t commanded after o_t, and the rewards r_t that followed."""

    scenario: Scenario
    observations: tuple[Observation, ...]
    actions_mps2: np.ndarray
    """(T, n) commanded accelerations, clipped to the limit; the executed ones for SUMO's own rules."""
    rewards: np.ndarray
    """(T,) reward of each step."""
    metrics: dict[str, float | int | bool]


def episode_columns(observations: tuple[Observation, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, n) speed, route position and status of every observation."""
    return (columns(observations, "speed"), columns(observations, "route_pos"),
            columns(observations, "status_codes", np.int64))


def _executed(speed: np.ndarray, status: np.ndarray, dt_s: float) -> np.ndarray:
    """(T, n) speed change per step of vehicles driving at both ends of it, 0 elsewhere [m/s^2]."""
    both = (status[:-1] == DRIVING) & (status[1:] == DRIVING)
    return np.where(both, np.diff(speed, axis=0) / dt_s, 0.0)


STOP_MPS = 0.1
"""A vehicle slower than this before the junction box counts as having stopped there [m/s]."""


def stopped_share(observations: tuple[Observation, ...], box_entry_m: np.ndarray) -> float:
    """Share of the vehicles that entered which stood still (below `STOP_MPS`) before the box."""
    return _stopped_share(*episode_columns(observations), box_entry_m)


def _stopped_share(speed: np.ndarray, pos: np.ndarray, status: np.ndarray, box_entry_m: np.ndarray) -> float:
    stopped = ((status == DRIVING) & (speed < STOP_MPS) & (pos < box_entry_m)).any(axis=0)
    entered = (status != WAITING).any(axis=0)
    return float(stopped[entered].mean()) if entered.any() else 0.0


def episode_record(env: IntersectionEnv, observations: list[Observation], actions: list, rewards: list[float],
                   drives: bool = True) -> EpisodeRecord:
    """The record of the episode `env` has just played: the commanded accelerations clipped to the limit
    (SUMO's own rules: the executed ones) and the metrics, from speed, position and status read out of
    the observations once."""
    observations, rewards = tuple(observations), np.asarray(rewards)
    speed, pos, status = episode_columns(observations)
    executed = _executed(speed, status, env.cfg.dt_s)
    lim = env.cfg.accel_limit_mps2
    acts = np.clip(np.nan_to_num(np.asarray(actions, dtype=float)), -lim, lim) if drives else executed
    stopped = _stopped_share(speed, pos, status, np.array([r.box_entry_m for r in env.vehicle_routes]))
    return EpisodeRecord(env.scenario, observations, acts, rewards, summarise(env, observations, rewards, executed,
                                                                             stopped))


def run_episode(env: IntersectionEnv, controller: Controller, scenario: Scenario) -> EpisodeRecord:
    """Play the scenario to its end (all left, a collision if the env ends there, or the time limit)."""
    obs = env.reset(scenario, drive=controller.drives)
    controller.reset(env.context)
    observations, actions, rewards = [obs], [], []
    while True:
        accel = controller.act(obs) if controller.drives else None
        result = env.step(accel)
        actions.append(accel)
        rewards.append(result.reward)
        obs = result.obs
        observations.append(obs)
        if result.terminated or result.truncated:
            break
    record = episode_record(env, observations, actions, rewards, controller.drives)
    extra = getattr(controller, "episode_metrics", None)  # a filtered controller's interventions
    if extra is not None:
        record.metrics.update(extra())
    return record


def _mean_s(delays_s: np.ndarray) -> float:
    """Mean of the delays of the vehicles that left; NaN where none did (or there are none). The sum and
    the division of `np.nanmean`, without its checks."""
    left = ~np.isnan(delays_s)
    n = int(left.sum())
    return float(np.where(left, delays_s, 0.0).sum() / n) if n else float("nan")


def summarise(env: IntersectionEnv, observations: tuple[Observation, ...], rewards: np.ndarray,
              executed: np.ndarray, stopped: float) -> dict[str, float | int | bool]:
    """The episode's metrics; `executed` and `stopped` as `episode_record` worked them out."""
    last = observations[-1]
    all_left = sum(st == LEFT for st in last.status_codes) + env.dropped == len(last.status_codes)
    delays, human = env.delays_s(), np.array(env.human, dtype=bool)
    return {
        "length_s": round(last.time_s, 6),
        "return": float(rewards.sum()),
        "collision": bool(env.collision_sumo or env.collision_geometric),
        "collision_sumo": bool(env.collision_sumo),
        "collision_geometric": bool(env.collision_geometric),
        "collisions": len(env.collision_pairs),
        "collision_with_human": any(env.human[i] or env.human[j] for i, j in env.collision_pairs),
        "humans": sum(env.human),
        "mean_delay_s": _mean_s(delays),
        "mean_delay_automated_s": _mean_s(delays[~human]),
        "mean_delay_human_s": _mean_s(delays[human]),
        "stopped_share": stopped,
        "vehicles_entered": sum(st != WAITING for st in last.status_codes),
        "vehicles_left": sum(st == LEFT for st in last.status_codes),
        "stuck": bool(not all_left and not (env.collision_sumo or env.collision_geometric)),
        "steps": len(rewards),
        "max_abs_accel_mps2": float(np.abs(executed).max()) if executed.size else 0.0,
    }
