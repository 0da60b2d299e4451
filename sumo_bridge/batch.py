"""Many episodes at once in one simulation: each on its own copy of a tiled net, one step for all.

A batch policy sees every running episode's observation together, so a neural policy can act for all
of them in one forward pass. Episodes are independent: each copy is far from the others.
"""
from __future__ import annotations

from collections import deque
from typing import Protocol

import numpy as np

from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.episode import EpisodeRecord, episode_record
from sumo_bridge.scenarios import Scenario
from sumo_bridge.session import SumoSession
from sumo_bridge.netbuild import net_file
from sumo_bridge.types import EpisodeContext, Observation


class BatchPolicy(Protocol):
    def reset_slot(self, slot: int, context: EpisodeContext) -> None: ...

    def act_batch(self, slots: list[int], observations: list[Observation]) -> list[np.ndarray]: ...


class TiledEnvs:
    """`copies` environments sharing one SUMO session on a tiled net."""

    def __init__(self, cfg: EnvConfig, copies: int) -> None:
        path = net_file(cfg.network, "priority", copies=copies)
        session = SumoSession(path, cfg.dt_s, cfg.vehicle)
        self.envs = [IntersectionEnv(cfg, "priority", copy=c, copies=copies, session=session)
                     for c in range(copies)]
        self.session = session


def run_batched(tiled: TiledEnvs, policy: BatchPolicy, scenarios: list[Scenario]) -> list[EpisodeRecord]:
    """Play every scenario, as many at a time as there are copies; records come back in scenario order."""
    queue = deque(enumerate(scenarios))
    slots: dict[int, dict] = {}
    records: dict[int, EpisodeRecord] = {}

    def start(slot: int) -> None:
        k, scenario = queue.popleft()
        tiled.envs[slot].begin(scenario)
        slots[slot] = {"k": k, "obs": [], "actions": [], "rewards": [], "started": False}

    for slot in range(min(len(tiled.envs), len(queue))):
        start(slot)
    while slots:
        events = tiled.session.step()
        ready = []
        for slot, st in list(slots.items()):
            env = tiled.envs[slot]
            result = env.absorb(events)
            if not st["started"]:
                st["started"] = True
                policy.reset_slot(slot, env.context)
            else:
                st["rewards"].append(result.reward)
            st["obs"].append(result.obs)
            if st["rewards"] and (result.terminated or result.truncated):
                records[st["k"]] = _record(env, st, getattr(policy, "slot_metrics", None), slot)
                del slots[slot]
                if queue:
                    start(slot)
                continue
            ready.append(slot)
        if ready:
            actions = policy.act_batch(ready, [slots[s]["obs"][-1] for s in ready])
            for slot, accel in zip(ready, actions):
                tiled.envs[slot].apply(accel)
                slots[slot]["actions"].append(accel)
    return [records[k] for k in range(len(scenarios))]


def _record(env: IntersectionEnv, st: dict, slot_metrics, slot: int) -> EpisodeRecord:
    record = episode_record(env, st["obs"], st["actions"], st["rewards"])
    if slot_metrics is not None:  # a filtered policy's interventions
        record.metrics.update(slot_metrics(slot))
    return record
