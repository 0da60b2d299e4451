"""`intersect export`: a finished dataset as a Minari dataset (the Farama standard offline-RL libraries
read), with the Gymnasium wrapper's spec, so that d3rlpy, CORL and others can train on it.

Each episode becomes: observations (T + 1, slots, 7) in the wrapper's form (the state before each
action, then the final one), the T commanded accelerations, the T rewards, and terminations and
truncations per step (the last step terminates when every vehicle has left or two collided, and is
truncated otherwise). The suite's own fields (source, scenario index, seed, return) go to each
episode's infos. Minari writes under MINARI_DATASETS_PATH (default ~/.minari/datasets).
"""
from __future__ import annotations

import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dt.dataset import Dataset, DatasetError
from experiments.config import build_section
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig
from sumo_bridge.types import LEFT

CHUNK_EPISODES = 500
"""Episodes handed to Minari at a time: memory stays bounded whatever the dataset's size."""


def _setting(data: Dataset) -> tuple[EnvConfig, ScenarioConfig]:
    """The env and scenario sections the dataset was made with (its manifest's config)."""
    config = data.manifest.get("config", {})
    where = data.path / "manifest.json"
    return (build_section(EnvConfig, config.get("env"), f"{where}: env"),
            build_section(ScenarioConfig, config.get("scenario"), f"{where}: scenario"))


def episodes(data: Dataset, space) -> Iterator:
    """Minari episode buffers of every episode the dataset holds, in its order."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from sumo_bridge.gym_env import observation_array

    for i in range(data.n_episodes):
        ep = data.episode(i)
        meta, steps = ep["meta"], len(ep["rewards"])
        states = np.concatenate([ep["states"], ep["final_state"][None]])
        status = np.concatenate([ep["status"], ep["final_status"][None]])
        terminated = bool(meta["collision"]) or bool(np.all(ep["final_status"] == LEFT))
        last = np.arange(steps) == steps - 1
        yield EpisodeBuffer(
            id=i, observations=observation_array(states, status, space), actions=ep["actions"].astype(np.float32),
            rewards=ep["rewards"], terminations=last & terminated, truncations=last & (not terminated),
            infos={"source": np.full(steps + 1, int(meta["source"])), "scenario": np.full(steps + 1, int(meta["index"])),
                   "seed": np.full(steps + 1, int(meta["seed"]))})


def _chunks(items: Iterator, size: int) -> Iterator[list]:
    chunk = []
    for item in items:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def export_minari(dataset_dir: Path, dataset_id: str, chunk_episodes: int = CHUNK_EPISODES):
    """Write the dataset at `dataset_dir` as Minari dataset `dataset_id`; returns it (a MinariDataset).
    Every shard is checked before anything is written, and a failed export leaves no dataset behind."""
    try:
        import minari
        from minari.storage import get_dataset_path
    except ImportError as exc:
        raise ConfigError("intersect export needs minari: pip install 'intersect[minari]'") from exc
    from sumo_bridge.gym_env import ENV_ID, env_spec, spaces

    data = Dataset(dataset_dir, verify=True)  # a corrupt or missing shard: one line naming it
    if data.version < 3:
        raise DatasetError(f"{dataset_dir}: format {data.version} keeps no final observations; make the "
                           f"dataset again with this version of the suite to export it")
    if dataset_id in minari.list_local_datasets() or get_dataset_path(dataset_id).exists():
        raise ConfigError(f"a Minari dataset '{dataset_id}' exists already at {get_dataset_path(dataset_id)}")
    env_cfg, scenario_cfg = _setting(data)
    spec = env_spec(env_cfg, scenario_cfg)
    made = None
    try:
        for chunk in _chunks(episodes(data, spaces(env_cfg, scenario_cfg)[0]), chunk_episodes):
            if made is None:
                with warnings.catch_warnings():  # its advice to name an author, a permalink and an eval env
                    warnings.simplefilter("ignore", UserWarning)
                    made = minari.create_dataset_from_buffers(
                        dataset_id, chunk, env=spec, eval_env=spec, algorithm_name="intersect: expert and collision episodes",
                        description=f"{ENV_ID} episodes exported from {dataset_dir} by intersect export")
            else:
                made.storage.update_episodes(chunk)
    except BaseException as exc:
        shutil.rmtree(get_dataset_path(dataset_id), ignore_errors=True)
        if isinstance(exc, ValueError):  # Minari's refusal of a malformed id
            raise ConfigError(f"Minari refused the dataset '{dataset_id}': {exc}") from exc
        raise
    return minari.load_dataset(dataset_id)

