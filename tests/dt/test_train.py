"""Training runs: checkpoints without pickle, exact resume, refusing another config."""
from __future__ import annotations

import signal
import time

import pytest
import torch
from safetensors.torch import load_file

from dt.train import load_model
from experiments.config import load_experiment
from experiments.generate import generate
from tests.cli import intersect, intersect_here, intersect_in_background

pytestmark = pytest.mark.sumo

TRAIN = """
dataset:
  shard_episodes: 10
train:
  iterations: 3
  steps_per_iteration: 15
  batch_size: 8
  warmup_steps: 5
  torch_threads: 1
model:
  context_k: 6
  n_layer: 1
  n_head: 2
  n_embd: 16
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    folder = tmp_path_factory.mktemp("train")
    cfg = folder / "t.yaml"
    cfg.write_text(TRAIN)
    data = folder / "data"
    generate(load_experiment(cfg), data, episodes=12, workers=1, progress=False)
    return cfg, data



def assert_same_run(a_dir, b_dir) -> None:
    """Two run folders hold the same weights, bit for bit, and the same losses."""
    a = load_file(a_dir / "checkpoint" / "model.safetensors")
    b = load_file(b_dir / "checkpoint" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert (a_dir / "loss.csv").read_text() == (b_dir / "loss.csv").read_text()


def test_train_writes_a_loadable_checkpoint_and_a_loss_curve(setup, tmp_path):
    cfg, data = setup
    out = tmp_path / "run"
    done = intersect("train", "--config", str(cfg), "--dataset", str(data), "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert (out / "loss.png").stat().st_size > 1000
    rows = (out / "loss.csv").read_text().splitlines()
    assert rows[0] == "step,iteration,loss,learning_rate" and len(rows) == 1 + 45
    model, norm, info = load_model(out)
    stored = load_file(out / "checkpoint" / "model.safetensors")
    assert all(torch.equal(stored[k], v) for k, v in model.state_dict().items())
    assert info["iterations_done"] == 3 and norm.return_scale == 1000.0 and norm.target_return > 0
    assert not list(out.rglob("*.pt")) and not list(out.rglob("*.pkl"))


def test_without_a_terminal_progress_is_a_line_per_iteration_not_bar_redraws(setup, tmp_path):
    cfg, data = setup
    done = intersect("train", "--config", str(cfg), "--dataset", str(data), "--out", str(tmp_path / "run"))
    assert done.returncode == 0, done.stderr
    clock = [line for line in done.stdout.splitlines() if " s per step on " in line]
    assert len(clock) == 1 and clock[0].startswith("train: ") and "on cpu (" in clock[0], done.stdout
    assert float(clock[0].split()[1]) > 0
    lines = [line for line in done.stdout.splitlines() if line.startswith("train: iteration")]
    assert [line.split(",")[0] for line in lines] == [f"train: iteration {i}/3" for i in (1, 2, 3)]
    losses = [float(line.rsplit(" ", 1)[1]) for line in lines]
    assert all(loss > 0 for loss in losses)
    assert "\r" not in done.stdout + done.stderr


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_same_weights(setup, tmp_path):
    cfg, data = setup
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(whole),
                          "--no-progress").returncode == 0
    proc = intersect_in_background("train", "--config", str(cfg), "--dataset", str(data), "--out", str(cut),
                                   "--no-progress")
    deadline = time.time() + 120
    while not (cut / "checkpoint" / "model.json").exists() and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    again = intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(cut),
                           "--no-progress")
    assert again.returncode == 0, again.stderr
    assert_same_run(whole, cut)


def test_resuming_with_another_config_is_refused(setup, tmp_path):
    cfg, data = setup
    out = tmp_path / "run"
    assert intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(out),
                          "--no-progress").returncode == 0
    other = tmp_path / "other.yaml"
    other.write_text(TRAIN.replace("n_embd: 16", "n_embd: 32"))
    done = intersect_here("train", "--config", str(other), "--dataset", str(data), "--out", str(out),
                          "--no-progress")
    assert done.returncode == 2 and "different config" in done.stderr and "model" in done.stderr


@pytest.mark.slow
def test_more_iterations_continue_a_finished_run_to_the_weights_of_a_longer_one(setup, tmp_path):
    cfg, data = setup
    short, longer = tmp_path / "short.yaml", tmp_path / "longer.yaml"
    short.write_text(TRAIN.replace("iterations: 3", "iterations: 2"))
    longer.write_text(TRAIN.replace("iterations: 3", "iterations: 4"))
    whole, grown = tmp_path / "whole", tmp_path / "grown"
    for config, out in ((longer, whole), (short, grown), (cfg, grown), (longer, grown)):
        done = intersect_here("train", "--config", str(config), "--dataset", str(data), "--out", str(out),
                              "--no-progress")
        assert done.returncode == 0, done.stderr
    assert_same_run(whole, grown)
    _, _, info = load_model(grown)
    assert info["iterations_done"] == 4 and info["config"]["train"]["iterations"] == 4
    fewer = intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(grown),
                           "--no-progress")
    assert fewer.returncode == 2 and "holds 4 training iterations, more than the 3 asked for" in fewer.stderr
    assert len(fewer.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_run_from_before_a_setting_existed_resumes_when_the_setting_is_at_its_default(setup, tmp_path):
    import json

    cfg, data = setup
    short = tmp_path / "short.yaml"
    short.write_text(TRAIN.replace("iterations: 3", "iterations: 2"))
    out = tmp_path / "run"
    assert intersect_here("train", "--config", str(short), "--dataset", str(data), "--out", str(out),
                          "--no-progress").returncode == 0
    info_file = out / "checkpoint" / "model.json"
    info = json.loads(info_file.read_text())
    del info["config"]["train"]["change_weight"], info["config"]["model"]["action_horizon"]
    info_file.write_text(json.dumps(info))
    done = intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(out),
                          "--no-progress")
    assert done.returncode == 0, done.stderr
    assert json.loads(info_file.read_text())["iterations_done"] == 3
    weighted = tmp_path / "weighted.yaml"
    weighted.write_text(TRAIN.replace("iterations: 3", "iterations: 4").replace("torch_threads: 1",
                                                                                "torch_threads: 1\n  change_weight: 2"))
    done = intersect_here("train", "--config", str(weighted), "--dataset", str(data), "--out", str(out),
                          "--no-progress")
    assert done.returncode == 2 and "differs in: train" in done.stderr


def test_a_model_with_action_chunks_trains_and_its_windows_reach_the_steps_ahead(setup, tmp_path):
    from dt.config import TrainConfig, window_steps

    cfg, data = setup
    chunked = tmp_path / "chunked.yaml"
    chunked.write_text(TRAIN.replace("n_embd: 16", "n_embd: 16\n  action_horizon: 5"))
    out = tmp_path / "run"
    done = intersect_here("train", "--config", str(chunked), "--dataset", str(data), "--out", str(out),
                          "--no-progress")
    assert done.returncode == 0, done.stderr
    model, _, info = load_model(out)
    assert info["model"]["action_horizon"] == 5 and model.predict_action.out_features == 5 * 5
    assert len((out / "loss.csv").read_text().splitlines()) == 1 + 45
    experiment = load_experiment(chunked)
    assert window_steps(experiment.model, experiment.train) == 2 * 6 + 4
    assert window_steps(experiment.model, TrainConfig(sequence_steps=9)) == 9 + 4


def test_a_missing_dataset_is_one_line(setup, tmp_path):
    cfg, _ = setup
    done = intersect_here("train", "--config", str(cfg), "--dataset", str(tmp_path / "none"), "--no-progress",
                     "--out", str(tmp_path / "run"))
    assert done.returncode == 2 and "manifest.json missing" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_on_a_cpu_training_keeps_the_cheap_masks_and_the_clock_speaks_once():
    from dt.config import DTConfig
    from dt.model import DecisionTransformer
    from dt.train import StepClock, for_training, to_device

    cpu = torch.device("cpu")
    model = for_training(DecisionTransformer(DTConfig(n_layer=1, n_embd=16, n_head=2, dropout=0.1)), cpu)
    assert not any(getattr(m, "fused", False) for m in model.modules())  # CPU results stay as they were
    t = torch.arange(6.0)
    assert torch.equal(to_device(t, cpu), t)
    said = []
    clock = StepClock(cpu, "fp32", said.append, timed=3)
    for _ in range(10):
        clock.tick()
    assert len(said) == 1 and said[0].startswith("train: ") and "s per step on cpu (fp32), measured over 3 steps" in said[0]


def test_loss_weights_drop_padding_and_parked_slots_and_stress_changes_of_action():
    import numpy as np

    from dt.train import Normaliser, batch_tensors

    k, n = 4, 5
    batch = {"states": np.zeros((1, k, n, 6), np.float32), "route_pos": np.zeros((1, k, n), np.float32),
             "status": np.ones((1, k, n), np.int8), "rtg": np.zeros((1, k), np.float32),
             "timesteps": np.arange(k, dtype=np.int32)[None], "mask": np.array([[1, 1, 1, 0]], np.float32),
             "actions": np.tile(np.array([0.0, 0.0, 1.5, 1.5], np.float32)[None, :, None], (1, 1, n)),
             "humans": np.zeros((1, k, n), np.uint8)}
    batch["status"][0, :, 4] = 0  # slot 4 waits throughout
    norm = Normaliser(np.zeros(50), np.ones(50), 1000.0, 0.0)
    *_, plain = batch_tensors(batch, norm, torch.device("cpu"))
    *_, weighted = batch_tensors(batch, norm, torch.device("cpu"), change_weight=10.0)
    assert plain[0, :, 0].tolist() == [1, 1, 1, 0] and plain[0, :, 4].tolist() == [0, 0, 0, 0]
    assert weighted[0, :, 0].tolist() == [1, 1, 10, 0] and weighted[0, :, 4].tolist() == [0, 0, 0, 0]
    batch["humans"][0, :, 1] = 1  # slot 1 is a human driver: its recorded command moved nothing
    _, states, *_, mixed = batch_tensors(batch, norm, torch.device("cpu"))
    assert mixed[0, :, 1].tolist() == [0, 0, 0, 0] and mixed[0, :, 0].tolist() == [1, 1, 1, 0]
    assert states.shape == (1, k, 55) and states[0, :, 50:].tolist() == [[0, 1, 0, 0, 0]] * k  # the flags, last


def test_a_model_saved_before_the_human_flags_loads_with_them_at_zero(setup, tmp_path):
    from safetensors.torch import save_file

    cfg, data = setup
    out = tmp_path / "run"
    assert intersect_here("train", "--config", str(cfg), "--dataset", str(data), "--out", str(out),
                          "--no-progress").returncode == 0
    weights = out / "checkpoint" / "model.safetensors"
    saved = load_file(weights)
    assert torch.count_nonzero(saved["human.weight"]) == 0  # trained without human drivers: untouched
    save_file({k: v for k, v in saved.items() if k != "human.weight"}, weights)  # as saved before them
    model, _, _ = load_model(out)
    assert torch.count_nonzero(model.human.weight) == 0
    save_file({k: v for k, v in saved.items() if k != "embed_state.weight"}, weights)
    with pytest.raises(Exception, match="missing"):
        load_model(out)
