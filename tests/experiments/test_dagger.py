"""DAgger rounds: rollout shards, their returns-to-go and labels, the CLI, and resuming."""
from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.torch import load_file

from dt.dataset import (EPISODE_DTYPE, EXPERT_SOURCE, FORMAT_VERSION, SOURCES, Dataset, ShardData, write_json_atomic,
                        write_shard)
from experiments.config import load_experiment
from experiments.dagger import DaggerConfig
from experiments.generate import generate
from sumo_bridge.errors import ConfigError
from tests.cli import intersect, intersect_here
from tests.dt.test_rollout import CONFIG as TINY

CONFIG = TINY + """dagger:
  rounds: 2
  episodes: 4
  steps: 6
  batch: 2
"""


def test_a_rollout_is_given_the_returns_to_go_the_model_had(tmp_path):
    rewards = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    episodes = np.zeros(2, EPISODE_DTYPE)
    episodes[0] = (0, 4, 0, SOURCES["aim"], 0, 0, rewards.sum())
    episodes[1] = (4, 4, 1, SOURCES["rollout"], 0, 1, 50.0)  # started from 50, collided
    n = 8
    shard = ShardData(np.zeros((n, 5, 6), np.float32), np.ones((n, 5), np.int8), np.zeros((n, 5), np.float32),
                      np.zeros((n, 5), np.float32), np.concatenate([rewards, rewards]), np.tile(np.arange(4), 2),
                      episodes, np.zeros((2, 5, 6), np.float32), np.full((2, 5), 2, np.int8), np.zeros((2, 5), np.uint8))
    digest = write_shard(shard, tmp_path / "s")
    write_json_atomic({"format_version": FORMAT_VERSION,
                       "shards": [{"name": "s", "source": "rollout", "episodes": 2, "checksum": digest}]},
                      tmp_path / "manifest.json")
    windows = Dataset(tmp_path).windows(4, 64, np.random.default_rng(0))
    seen = {tuple(np.round(r[m > 0], 3)) for r, m in zip(windows["rtg"], windows["mask"])}
    assert (10.0, 9.0, 7.0, 4.0) in seen  # the expert's: what followed
    assert (50.0, 49.0, 47.0, 44.0) in seen  # the rollout's: 50 less what came before
    assert (47.0, 44.0) in seen  # a window that starts late keeps counting from the start


def test_dagger_settings_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="state alone"):
        DaggerConfig(expert="aim")
    bad = tmp_path / "bad.yaml"
    bad.write_text("dagger:\n  rollout_share: 0\n")
    with pytest.raises(ConfigError, match="dagger.rollout_share"):
        load_experiment(bad)


def test_rollouts_made_with_other_settings_are_not_reused(tmp_path):
    from experiments.dagger import prepare_rollouts

    folder = prepare_rollouts(tmp_path / "rollouts", {"dagger": {"episodes": 4}})
    (folder / "shard-rollout-00000").mkdir()
    assert (prepare_rollouts(folder, {"dagger": {"episodes": 4}}) / "shard-rollout-00000").is_dir()
    assert not (prepare_rollouts(folder, {"dagger": {"episodes": 5}}) / "shard-rollout-00000").exists()
    assert json.loads((folder / "setting.json").read_text()) == {"dagger": {"episodes": 5}}


@pytest.mark.slow
@pytest.mark.sumo
def test_labels_are_the_experts_commands_in_the_states_the_model_met(tmp_path):
    # The tiny untrained model drives; at every step the label is what a fresh aim-replan commands
    # when shown that one observation, and the model's own actions are something else.
    from aim.manager import AimConfig, AimReplanController
    from experiments.dagger import LabelledRollouts
    from sumo_bridge.batch import TiledEnvs, run_batched
    from sumo_bridge.env import EnvConfig
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG)
    generate(load_experiment(cfg), tmp_path / "data", episodes=12, workers=1, progress=False)
    run = tmp_path / "run"
    assert intersect_here("train", "--config", str(cfg), "--dataset", str(tmp_path / "data"), "--out",
                          str(run), "--no-progress", "--workers", "1").returncode == 0
    tiled = TiledEnvs(EnvConfig(), 2)
    policy = LabelledRollouts(str(run), "aim-replan", AimConfig())
    scenarios = [make_scenario("four_way", ScenarioConfig(), "rollout", 0, i) for i in range(2)]
    records = run_batched(tiled, policy, scenarios)
    differs = 0
    for slot, record in enumerate(records):
        fresh = AimReplanController()
        labels = policy.labels[record.scenario.index]
        assert len(labels) == len(record.observations) - 1
        for t, obs in enumerate(record.observations[:-1]):
            fresh.reset(tiled.envs[slot].context)
            driving = obs.status == 1
            assert np.allclose(fresh.act(obs)[driving], labels[t][driving])
            differs += int(not np.allclose(record.actions_mps2[t][driving], np.clip(labels[t], -1.5, 1.5)[driving]))
    assert differs > 0


@pytest.mark.slow
@pytest.mark.sumo
def test_dagger_rounds_through_the_cli_and_an_interrupted_run_ends_the_same(tmp_path):
    from dataclasses import asdict

    from experiments.dagger import train_with_dagger

    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(CONFIG)
    cfg = load_experiment(cfg_file)
    generate(cfg, tmp_path / "data", episodes=12, workers=1, progress=False)
    full = tmp_path / "full"
    done = intersect("train", "--config", str(cfg_file), "--dataset", str(tmp_path / "data"), "--out", str(full),
                     "--no-progress", "--workers", "2")
    assert done.returncode == 0, done.stderr
    assert "2 DAgger rounds" in done.stdout
    info = json.loads((full / "checkpoint" / "model.json").read_text())
    assert info["dagger_rounds_done"] == 2 and len(info["dagger_rollout_collision_rate"]) == 2
    rollouts = Dataset(full / "rollouts")
    assert rollouts.n_episodes == 8
    assert {int(rollouts.episode(i)["meta"]["source"]) for i in range(8)} == {SOURCES["rollout"]}
    assert len(open(full / "loss.csv").read().splitlines()) == 1 + 30 + 2 * 6

    class Stop(Exception):
        pass

    def stop_in_round_two(text: str) -> None:
        if text.startswith("dagger round 2/"):
            raise Stop  # after round 2's rollouts are written, before its training

    part = tmp_path / "part"
    args = (cfg.model, cfg.train, cfg.dagger, cfg.env, cfg.scenario, cfg.aim, tmp_path / "data", part,
            {"model": asdict(cfg.model), "train": asdict(cfg.train)})
    n_aim = Dataset(tmp_path / "data").manifest["episodes"][EXPERT_SOURCE]
    share = {"collision_episodes": int(round(cfg.evaluate.model_share * n_aim))}  # as `intersect train` uses
    with pytest.raises(Stop):
        train_with_dagger(*args, workers=1, progress=False, say=stop_in_round_two, **share)
    assert json.loads((part / "checkpoint" / "model.json").read_text())["dagger_rounds_done"] == 1
    train_with_dagger(*args, workers=1, progress=False, say=lambda text: None, **share)
    a, b = load_file(full / "checkpoint" / "model.safetensors"), load_file(part / "checkpoint" / "model.safetensors")
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
    changed = tmp_path / "changed.yaml"
    changed.write_text(CONFIG.replace("steps: 6", "steps: 7"))
    done = intersect_here("train", "--config", str(changed), "--dataset", str(tmp_path / "data"), "--out",
                          str(part), "--no-progress", "--workers", "1")
    assert done.returncode == 2 and "other dagger" in done.stderr and done.stderr.count("\n") == 1
    longer = tmp_path / "longer.yaml"
    longer.write_text(CONFIG.replace("iterations: 1", "iterations: 2"))
    done = intersect_here("train", "--config", str(longer), "--dataset", str(tmp_path / "data"), "--out",
                          str(part), "--no-progress", "--workers", "1")
    assert done.returncode == 2 and "fine-tuned by DAgger" in done.stderr and done.stderr.count("\n") == 1
