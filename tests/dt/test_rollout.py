"""Train a tiny model, then drive SUMO with it through the CLI: the whole path end to end."""
from __future__ import annotations

import pandas as pd
import pytest

from experiments.config import load_experiment
from experiments.generate import generate
from tests.cli import intersect

pytestmark = pytest.mark.sumo

CONFIG = """
dataset:
  shard_episodes: 10
train:
  iterations: 1
  steps_per_iteration: 30
  batch_size: 8
  warmup_steps: 5
  torch_threads: 1
model:
  context_k: 6
  n_layer: 1
  n_head: 2
  n_embd: 16
"""



@pytest.mark.parametrize("encoder", ["flat", "vehicles"])
def test_train_then_simulate_end_to_end(tmp_path, encoder):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG + f"  state_encoder: {encoder}\n  vehicle_embd: 8\n  vehicle_heads: 2\n")
    generate(load_experiment(cfg), tmp_path / "data", episodes=12, workers=1, progress=False)
    run = tmp_path / "run"
    assert intersect("train", "--config", str(cfg), "--dataset", str(tmp_path / "data"), "--out", str(run),
                     "--no-progress").returncode == 0
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"sim{workers}"
        done = intersect("simulate", "--controller", "dt", "--model", str(run), "--scenarios", "6", "--batch", "3",
                         "--workers", workers, "--out", str(out), "--no-progress")
        assert done.returncode == 0, done.stderr
        outs.append((out / "episodes.csv").read_bytes())
    episodes = pd.read_csv(tmp_path / "sim1" / "episodes.csv")
    assert len(episodes) == 6 and (episodes["controller"] == "dt").all()
    assert episodes["max_abs_accel_mps2"].max() <= 1.5 + 1e-9
    assert outs[0] == outs[1]  # a batch is fixed by --batch, so results do not depend on the workers
    done = intersect("imitation", "--model", str(run), "--config", str(cfg), "--scenarios", "2")
    assert done.returncode == 0, done.stderr
    header, _, row = done.stdout.strip().splitlines()
    values = dict(zip(header.strip("| ").split(" | "), row.strip("| ").split(" | ")))
    assert int(values["steps"]) > 100 and 0 <= float(values["mae_mps2"]) <= 3.0


def test_imitation_of_a_missing_model_is_one_line(tmp_path):
    done = intersect("imitation", "--model", str(tmp_path / "none"), "--scenarios", "2")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "no trained model" in done.stderr


def test_dt_without_a_model_is_one_line(tmp_path):
    done = intersect("simulate", "--controller", "dt", "--scenarios", "2", "--out", str(tmp_path), "--no-progress")
    assert done.returncode == 2 and "needs --model" in done.stderr
    done = intersect("simulate", "--controller", "dt", "--model", str(tmp_path / "none"), "--scenarios", "2",
                     "--out", str(tmp_path), "--no-progress")
    assert done.returncode == 2 and "no trained model" in done.stderr


def test_continuous_flow_gives_each_driving_vehicle_a_slot_and_frees_it_on_leaving():
    from dt.policy import _assign_slots
    from sumo_bridge.errors import SimulationError

    slots = [-1, -1, -1]
    _assign_slots(slots, (1, 0, 1, 0))
    assert slots == [0, 2, -1]
    _assign_slots(slots, (2, 1, 1, 0))  # 0 left, 1 entered: 1 takes the freed slot
    assert slots == [1, 2, -1]
    _assign_slots(slots, (2, 1, 1, 1))
    assert slots == [1, 2, 3]
    with pytest.raises(SimulationError, match="more vehicles are driving than the model has slots"):
        _assign_slots(slots, (1, 1, 1, 1))
