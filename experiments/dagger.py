"""DAgger rounds after offline training: the model drives, a state-only expert labels what it sees.

Offline, the model only ever sees the expert's own states, so a small error takes it where the data
never went. Each round here lets the trained model drive `dagger.episodes` new scenarios in SUMO
(batched, as `intersect simulate` does); at every step the expert (`aim-replan`, whose command is a
function of the state alone) is asked what it would command there. Those episodes, with the expert's
commands as their actions and the returns-to-go the model was given, become a dataset of their own
(`<run>/rollouts/`), and the model is trained on for `dagger.steps` steps on batches drawn from both
datasets. Not in the paper, whose training is offline only; `dagger.rounds: 0` (the default) is that.

A round's rollout shard and the checkpoint after it are written atomically, and each round is seeded
by its number alone, so an interrupted run resumes at the round it was in and ends with the same
weights as one that was not interrupted.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aim.manager import AimConfig
from dt.dataset import (EPISODE_DTYPE, FORMAT_VERSION, SOURCES, STEP_ARRAYS, Dataset, DatasetError, ShardData,
                        final_arrays, verify_shard, write_json_atomic, write_shard)
from dt.config import DTConfig, TrainConfig, window_steps
from experiments.process import WorkerPool
from experiments.registry import LABELLER, check_names, make_controller
from experiments.selection import SelectionConfig, select_model
from experiments.simulate import given_or_own
from sumo_bridge.env import EnvConfig
from sumo_bridge.episode import EpisodeRecord
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig, make_scenario
from sumo_bridge.types import Controller, EpisodeContext, Observation, columns, stacked_states



@dataclass(frozen=True)
class DaggerConfig:
    """Rounds of the model's own rollouts labelled by an expert, after the offline training."""

    rounds: int = 0
    """0: offline training only (the paper's)."""
    episodes: int = 1000
    """Rollouts per round, on scenarios of their own stream ('rollout'), new ones every round."""
    steps: int = 600
    """Training steps per round after its rollouts."""
    learning_rate: float = 1e-4
    """Constant learning rate of each round (a fresh AdamW)."""
    rollout_share: float = 0.5
    """Share of every batch drawn from the rollouts (the rest from the offline dataset)."""
    expert: str = LABELLER
    """The labeller (a controller whose command is a function of the state alone, `labels_any_state`;
    AIM's own remembers its grants), built with the experiment's `aim:` settings."""
    batch: int = 50
    """Rollouts played at once, one forward pass per step (one SUMO worker per batch)."""
    seed: int = 0

    def __post_init__(self) -> None:
        check_names((self.expert,), "dagger.expert", lambda t: t.labels_any_state and not t.needs_model,
                    "a controller whose command is a function of the state alone (labels_any_state)")
        for name in ("rounds", "seed"):
            if getattr(self, name) < 0:
                raise ConfigError(f"dagger.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("episodes", "steps", "batch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dagger.{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0:
            raise ConfigError(f"dagger.learning_rate must be > 0, got {self.learning_rate}")
        if not 0 < self.rollout_share <= 1:
            raise ConfigError(f"dagger.rollout_share must be in (0, 1], got {self.rollout_share}")


class LabelledRollouts:
    """A batch policy: the model's actions are applied, the expert's for the same observations kept."""

    def __init__(self, model_path: str, expert: str, aim: AimConfig) -> None:
        from dt.policy import BatchedDT

        self.model = BatchedDT(model_path)
        self.expert, self.aim = expert, aim
        self.experts: dict[int, Controller] = {}
        self.labels: dict[int, list[np.ndarray]] = {}
        """Per scenario index: the expert's command after each observation."""
        self._slot_scenario: dict[int, int] = {}

    def reset_slot(self, slot: int, context: EpisodeContext) -> None:
        self.model.reset_slot(slot, context)
        if slot not in self.experts:
            self.experts[slot] = make_controller(self.expert, sections={"aim": self.aim})
        self.experts[slot].reset(context)
        self._slot_scenario[slot] = context.scenario.index
        self.labels[context.scenario.index] = []

    def act_batch(self, slots: list[int], observations: list[Observation]) -> list[np.ndarray]:
        actions = self.model.act_batch(slots, observations)
        for slot, obs in zip(slots, observations):
            self.labels[self._slot_scenario[slot]].append(self.experts[slot].act(obs))
        return actions


_TILED: dict[tuple, object] = {}
"""This process's tiled environments (libsumo holds one simulation per process)."""


@dataclass(frozen=True)
class RolloutChunk:
    """One worker task: the model's rollouts of scenarios `indices`, labelled by the expert."""

    model_path: str
    indices: tuple[int, ...]
    cfg: DaggerConfig
    env: EnvConfig
    scenario: ScenarioConfig
    aim: AimConfig


def _collect_chunk(task: RolloutChunk) -> ShardData:
    import torch

    from sumo_bridge.batch import TiledEnvs, run_batched

    cfg, env = task.cfg, task.env
    torch.set_num_threads(1)
    key = (env, cfg.batch)
    if key not in _TILED or not _TILED[key].session.is_current:
        _TILED.clear()
        _TILED[key] = TiledEnvs(env, cfg.batch)
    policy = LabelledRollouts(task.model_path, cfg.expert, task.aim)
    scenarios = [make_scenario(env.network, task.scenario, "rollout", cfg.seed, i, per_combination=True)
                 for i in task.indices]
    records = run_batched(_TILED[key], policy, scenarios)
    lim = env.accel_limit_mps2
    labels = [np.clip(np.asarray(policy.labels[r.scenario.index], dtype=float), -lim, lim) for r in records]
    return pack_rollouts(records, labels, policy.model.target_return, cfg.seed)


def pack_rollouts(records: list[EpisodeRecord], labels: list[np.ndarray], target_return: float,
                  seed: int) -> ShardData:
    """Rollout episodes as a shard: the states the model met, the expert's commands as actions, and the
    return-to-go the model started from as each episode's return."""
    states, status, route_pos, rewards, steps = [], [], [], [], []
    index = np.zeros(len(records), dtype=EPISODE_DTYPE)
    offset = 0
    for k, (rec, lab) in enumerate(zip(records, labels)):
        obs = rec.observations[:-1]
        if len(lab) != len(obs):
            raise RuntimeError(f"rollout {rec.scenario.index}: {len(lab)} labels for {len(obs)} steps")
        states.append(stacked_states(obs).astype(np.float32))
        status.append(columns(obs, "status_codes", np.int8))
        route_pos.append(columns(obs, "route_pos").astype(np.float32))
        rewards.append(rec.rewards.astype(np.float32))
        steps.append(np.arange(len(obs), dtype=np.int32))
        index[k] = (offset, len(obs), rec.metrics["collision"], SOURCES["rollout"], seed, rec.scenario.index,
                    target_return)
        offset += len(obs)
    return ShardData(np.concatenate(states), np.concatenate(status), np.concatenate(route_pos),
                     np.concatenate(labels).astype(np.float32), np.concatenate(rewards), np.concatenate(steps), index,
                     *final_arrays([r.observations[-1] for r in records]))


def _concat(parts: list[ShardData]) -> ShardData:
    offsets = np.cumsum([0] + [len(p.rewards) for p in parts[:-1]])
    episodes = np.concatenate([p.episodes for p in parts])
    episodes["offset"] = np.concatenate([p.episodes["offset"] + o for p, o in zip(parts, offsets)])
    step_arrays = (np.concatenate([getattr(p, name) for p in parts]) for name in STEP_ARRAYS)
    return ShardData(*step_arrays, episodes, *(np.concatenate([getattr(p, name) for p in parts])
                                               for name in ("final_states", "final_status", "humans")))


def collect(model_path: Path, round_: int, cfg: DaggerConfig, env: EnvConfig, scenario: ScenarioConfig,
            aim: AimConfig, workers: int, pool: WorkerPool | None = None) -> ShardData:
    """Round `round_`'s rollouts: scenarios round * episodes .. of the 'rollout' stream, in batches of
    `cfg.batch` (fixed, so the shard does not depend on the number of workers)."""
    first = round_ * cfg.episodes
    indices = list(range(first, first + cfg.episodes))
    tasks = [RolloutChunk(str(model_path), tuple(indices[k:k + cfg.batch]), cfg, env, scenario, aim)
             for k in range(0, len(indices), cfg.batch)]
    if pool is None and workers <= 1:
        return _concat([_collect_chunk(t) for t in tasks])
    with given_or_own(pool, min(workers, len(tasks))) as pool:
        return _concat(list(pool.map(_collect_chunk, tasks)))


def _rollout_shard(out: Path, path: Path, round_: int, cfg: DaggerConfig, env: EnvConfig,
                   scenario: ScenarioConfig, aim: AimConfig, workers: int,
                   pool: WorkerPool | None) -> tuple[np.ndarray, str]:
    """The round's shard (its episode index and checksum): kept from an interrupted run if whole (it is
    made from the same checkpoint, so it is the same), else collected and written."""
    if path.is_dir():
        try:
            return np.load(path / "episodes.npy", allow_pickle=False), verify_shard(path)
        except (DatasetError, OSError, ValueError):
            shutil.rmtree(path)
    data = collect(out, round_, cfg, env, scenario, aim, workers, pool)
    return data.episodes, write_shard(data, path)


def prepare_rollouts(folder: Path, setting: dict) -> Path:
    """The rollouts folder, its settings recorded; rollouts left there with other settings (a run
    stopped before its first round ended, then changed) are removed, to be made again."""
    lock, plain = folder / "setting.json", json.loads(json.dumps(setting))
    if lock.is_file() and json.loads(lock.read_text()) != plain:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(plain, lock)
    return folder


def mixed_windows(base: Dataset, rollouts: Dataset, steps: int, batch: int, rollout_share: float):
    """A sampler of `batch` windows of `steps` steps, `rollout_share` of them (at least one) from the
    rollouts and the rest from the offline data."""
    n_rollout = max(1, int(round(rollout_share * batch)))

    def sample(rng: np.random.Generator) -> dict[str, np.ndarray]:
        part = rollouts.windows(steps, n_rollout, rng)
        if n_rollout == batch:
            return part
        rest = base.windows(steps, batch - n_rollout, rng)
        return {k: np.concatenate([rest[k], part[k]]) for k in part}

    return sample


def train_with_dagger(model_cfg: DTConfig, train_cfg: TrainConfig, dagger: DaggerConfig, env: EnvConfig,
                      scenario: ScenarioConfig, aim: AimConfig, data_dir: Path, out: Path, resolved_config: dict,
                      workers: int = 1, progress: bool = True, collision_episodes: int | None = None,
                      say=lambda text: print(text, flush=True),
                      selection: SelectionConfig = SelectionConfig(), tell=None,
                      pool: WorkerPool | None = None) -> dict:
    """Offline training (resumed if begun), then either the choice of the model among its iterations
    (`selection`) or the DAgger rounds not yet done, their rollouts in `workers` local processes or
    `pool`'s workers; returns the model info."""
    from dt.train import fine_tune, train  # torch, only where a model is trained

    if selection.scenarios and dagger.rounds:
        raise ConfigError("selection and dagger cannot be combined: DAgger fine-tunes the last iteration's model; "
                          "set selection.scenarios or dagger.rounds to 0")
    info = train(model_cfg, train_cfg, data_dir, out, resolved_config, progress, collision_episodes,
                 keep_iterations=selection.scenarios > 0)
    if selection.scenarios:
        record = select_model(out, train_cfg.iterations, selection, env, scenario, workers, progress, say, tell,
                              pool)
        return {**info, "selected_iteration": record["selected"]}
    shutil.rmtree(out / "selected", ignore_errors=True)  # chosen when selection was on: not the model now
    if dagger.rounds == 0:
        return info
    setting = {"dagger": asdict(dagger), "env": asdict(env), "scenario": asdict(scenario), "aim": asdict(aim)}
    done = info.get("dagger_rounds_done", 0)
    if done and info.get("dagger_setting") != json.loads(json.dumps(setting)):
        raise ConfigError(f"{out} holds DAgger rounds made with other dagger, env, scenario or aim settings; "
                          f"choose another --out or remove it")
    base = Dataset(data_dir, verify=False, collision_episodes=collision_episodes)
    folder = prepare_rollouts(out / "rollouts", setting)
    shards = list(info.get("dagger_shards", []))
    rates = list(info.get("dagger_rollout_collision_rate", []))
    steps = window_steps(model_cfg, train_cfg)
    for r in range(done, dagger.rounds):
        name = f"shard-rollout-{r:05d}"
        episodes, digest = _rollout_shard(out, folder / name, r, dagger, env, scenario, aim, workers, pool)
        rates = rates[:r] + [float(episodes["collision"].mean())]
        say(f"dagger round {r + 1}/{dagger.rounds}: {len(episodes)} rollouts, collision rate {rates[-1]:.3f}")
        shards = shards[:r] + [{"name": name, "source": "rollout", "episodes": len(episodes), "checksum": digest}]
        write_json_atomic({"format_version": FORMAT_VERSION, "shards": shards}, folder / "manifest.json")
        sample = mixed_windows(base, Dataset(folder), steps, train_cfg.batch_size, dagger.rollout_share)
        info = fine_tune(out, sample, dagger.steps, dagger.learning_rate, train_cfg, seed=train_cfg.seed * 1000 + r + 1,
                         info_update={"dagger_rounds_done": r + 1, "dagger_setting": setting, "dagger_shards": shards,
                                      "dagger_rollout_collision_rate": rates},
                         progress=progress)
    return info

