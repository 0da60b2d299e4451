"""`intersect generate`: the offline dataset, AIM episodes plus uncoordinated collision episodes.

Work is cut into shards whose content depends only on the config and the shard's position, so the
dataset is byte-identical whatever the number of workers or where they run, and an interrupted run
resumes by making only the shards that are missing. Workers return their shards' arrays and this
process writes them, so workers need no filesystem of their own (a Ray cluster's nodes).
"""
from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dt.dataset import (COLLISION_SOURCE, EPISODE_DTYPE, EXPERT_SOURCE, FORMAT_VERSION, SOURCES,
                        DatasetError, ShardData, final_arrays, verify_shard, write_json_atomic, write_shard)
from experiments.config import ExperimentConfig, episode_counts, resolved
from experiments.process import WorkerPool, in_order, settle_heap
from experiments.registry import COLLISION_MAKER, make_controller
from experiments.simulate import given_or_own
from sumo_bridge.env import IntersectionEnv
from sumo_bridge.episode import EpisodeRecord, run_episode
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import make_scenario
from sumo_bridge.types import Observation, columns, stacked_states


@dataclass(frozen=True)
class ShardSpec:
    """Episodes `first` .. `first + count - 1` of one source."""

    name: str
    source: str
    first: int
    count: int


def plan_shards(cfg: ExperimentConfig, n_free: int, n_col: int) -> list[ShardSpec]:
    size = cfg.dataset.shard_episodes
    specs = []
    for source, total in ((EXPERT_SOURCE, n_free), (COLLISION_SOURCE, n_col)):
        for k, first in enumerate(range(0, total, size)):
            specs.append(ShardSpec(f"shard-{source}-{k:05d}", source, first, min(size, total - first)))
    return specs


_ENVS: dict[tuple, IntersectionEnv] = {}
"""This process's environment (libsumo holds one simulation per process)."""


def _env(cfg: ExperimentConfig) -> IntersectionEnv:
    key = (cfg.env, "priority")
    if key not in _ENVS or not _ENVS[key].session.is_current:
        _ENVS.clear()
        _ENVS[key] = IntersectionEnv(cfg.env, "priority")
        settle_heap()
    return _ENVS[key]


def _collision_episode(cfg: ExperimentConfig, env: IntersectionEnv, c: int) -> tuple[EpisodeRecord, int]:
    """Collision episode c: the first of its candidate scenarios in which the uncoordinated run collides."""
    controller = make_controller(COLLISION_MAKER)
    tries = cfg.dataset.max_collision_tries
    for t in range(tries):
        index = c * tries + t
        record = run_episode(env, controller, make_scenario(cfg.env.network, cfg.scenario, "collision",
                                                             cfg.dataset.seed, index))
        if record.metrics["collision"]:
            return record, index
    raise DatasetError(f"no collision in {tries} uncoordinated scenarios for collision episode {c}")


def make_shard(cfg: ExperimentConfig, spec: ShardSpec) -> ShardData:
    """Run one shard's episodes in this process. Each episode is turned into arrays as soon as it ends, so
    its observations are freed then instead of piling up for the garbage collector to scan again and
    again (a twelfth of a shard's time when a thousand episodes' were kept)."""
    env = _env(cfg)
    controller = make_controller(cfg.dataset.expert, sections={"aim": cfg.aim}) if spec.source == EXPERT_SOURCE else None
    episodes = []
    for e in range(spec.first, spec.first + spec.count):
        if spec.source == EXPERT_SOURCE:
            scenario = make_scenario(cfg.env.network, cfg.scenario, "train", cfg.dataset.seed, e, per_combination=True)
            episodes.append(packed(run_episode(env, controller, scenario), e))
        else:
            episodes.append(packed(*_collision_episode(cfg, env, e)))
    return pack(episodes, SOURCES[spec.source], cfg.dataset.seed)


@dataclass(frozen=True)
class Packed:
    """One episode as a shard stores it: per step the state before the action, the action, its reward."""

    states: np.ndarray
    status: np.ndarray
    route_pos: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    collision: bool
    scenario_index: int
    episode_return: float
    final: Observation


def packed(rec: EpisodeRecord, scenario_index: int) -> Packed:
    obs = rec.observations[:-1]
    return Packed(stacked_states(obs).astype(np.float32), columns(obs, "status_codes", np.int8),
                  columns(obs, "route_pos").astype(np.float32), rec.actions_mps2.astype(np.float32),
                  rec.rewards.astype(np.float32), rec.metrics["collision"], scenario_index, rec.metrics["return"],
                  rec.observations[-1])


def pack(episodes: list[Packed], source: int, seed: int) -> ShardData:
    """Concatenate episodes into a shard."""
    index = np.zeros(len(episodes), dtype=EPISODE_DTYPE)
    offset = 0
    for k, ep in enumerate(episodes):
        n = len(ep.actions)
        index[k] = (offset, n, ep.collision, source, seed, ep.scenario_index, ep.episode_return)
        offset += n
    return ShardData(*(np.concatenate([getattr(ep, name) for ep in episodes])
                       for name in ("states", "status", "route_pos", "actions", "rewards")),
                     np.concatenate([np.arange(len(ep.actions), dtype=np.int32) for ep in episodes]), index,
                     *final_arrays([ep.final for ep in episodes]))


DATA_SECTIONS = ("aim", "dataset", "env", "scenario")
"""The config sections a dataset is made from (not how it is learnt from, chosen among or evaluated)."""


def _lock(cfg_data: dict, out: Path) -> None:
    """Record the config a dataset folder is being made from; refuse a folder made from another."""
    lock = out / "run.json"
    cfg_data = json.loads(json.dumps(cfg_data))  # as it reads back: lists, not tuples
    if lock.is_file():
        try:
            previous = json.loads(lock.read_text())
        except ValueError:
            previous = None
        if not isinstance(previous, dict) or not isinstance(previous.get("config"), dict):
            raise DatasetError(f"{lock} is damaged (not the record of a dataset); remove {out} or choose "
                               f"another --out")
        # earlier versions recorded other sections too (selection): only the data's are compared
        previous["config"] = {k: v for k, v in previous.get("config", {}).items() if k in DATA_SECTIONS}
        if previous != cfg_data:
            differ = sorted(k for k in set(previous) | set(cfg_data) if previous.get(k) != cfg_data.get(k))
            raise DatasetError(f"{out} holds a dataset made from a different config (differs in: "
                               f"{', '.join(differ)}); choose another --out or remove it")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(cfg_data, lock)


def generate(cfg: ExperimentConfig, out: Path, episodes: int | None = None, workers: int = 1,
             progress: bool = True, pool: WorkerPool | None = None) -> dict:
    """Make (or finish) the dataset in `out`, in `workers` local processes or `pool`'s workers; returns its
    manifest."""
    n_free, n_col = episode_counts(cfg, episodes)
    cfg = replace(cfg, dataset=replace(cfg.dataset, out_dir=str(out)))
    full = resolved(cfg)
    run = {"config": {k: full[k] for k in DATA_SECTIONS}, "episodes": {EXPERT_SOURCE: n_free, COLLISION_SOURCE: n_col},
           "format_version": FORMAT_VERSION}
    run["config"]["dataset"].pop("out_dir")  # where it lives, and the file's name, are not what it is
    try:
        _lock(run, out)
    except OSError as exc:
        raise ConfigError(f"cannot write the dataset to {out}: {exc.strerror or exc}") from exc
    specs = plan_shards(cfg, n_free, n_col)
    done = {s.name: verify_shard(out / s.name) for s in specs if _complete(out / s.name)}
    todo = [s for s in specs if s.name not in done]
    bar = tqdm(total=n_free + n_col, initial=sum(s.count for s in specs if s.name in done), unit="ep",
               desc=f"generate {out.name}", disable=None if progress else True, smoothing=0.1)
    for spec, data in _shards(cfg, todo, min(workers, len(todo) or 1), pool):
        done[spec.name] = write_shard(data, out / spec.name)
        bar.update(spec.count)
    bar.close()
    manifest = {**run, "shards": [{"name": s.name, "source": s.source, "episodes": s.count,
                                   "checksum": done[s.name]} for s in specs]}
    write_json_atomic(manifest, out / "manifest.json")
    return manifest


def _shards(cfg: ExperimentConfig, todo: list[ShardSpec], workers: int,
            pool: WorkerPool | None) -> Iterator[tuple[ShardSpec, ShardData]]:
    """Each shard of `todo` with its arrays, in order: made here, or in the workers with at most two
    shards per worker made and not yet written (a shard is tens of MB)."""
    if pool is None and workers <= 1:
        for spec in todo:
            yield spec, make_shard(cfg, spec)
        return
    with given_or_own(pool, workers) as pool:
        yield from zip(todo, in_order(pool, make_shard, ((cfg, spec) for spec in todo), 2 * pool.workers))


def _complete(folder: Path) -> bool:
    """Whether a shard folder from an earlier run is whole; a damaged one is removed to be made again."""
    if not folder.is_dir():
        stale = folder.with_name(folder.name + ".tmp")
        if stale.exists():
            shutil.rmtree(stale)
        return False
    try:
        verify_shard(folder)
        return True
    except DatasetError:
        shutil.rmtree(folder)
        return False
