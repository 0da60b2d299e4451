"""Train a tiny model, then drive SUMO with it through the CLI: the whole path end to end."""
from __future__ import annotations

import pandas as pd
import pytest

from aim.safety import Supervisor
from experiments.config import load_experiment
from experiments.generate import generate
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.types import DRIVING
from tests.cli import intersect_here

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


def trained(tmp_path, extra: str):
    """A tiny Decision Transformer of CONFIG plus `extra`, trained on 12 generated episodes: its
    experiment file and its run folder."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG + extra)
    generate(load_experiment(cfg), tmp_path / "data", episodes=12, workers=1, progress=False)
    run = tmp_path / "run"
    assert intersect_here("train", "--config", str(cfg), "--dataset", str(tmp_path / "data"), "--out",
                          str(run), "--no-progress").returncode == 0
    return cfg, run


def late_commands(model, scenarios: int, batch: int, from_s: float) -> list[tuple[float, float]]:
    """The DT's proposals (within the limits) and what the filter commanded, for every driving vehicle
    from `from_s` on, on the test scenarios that `intersect simulate` drives."""
    seen, real = [], Supervisor.correct

    def correct(sup, obs, proposed):
        out = real(sup, obs, proposed)
        if obs.time_s >= from_s:
            seen.extend((min(max(float(proposed[i]), -1.5), 1.5), float(out[i]))
                        for i, st in enumerate(obs.status_codes) if st == DRIVING)
        return out

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Supervisor, "correct", correct)
        simulate(SimulateJob(controller="dt+filter", scenarios=scenarios, model_path=str(model), batch=batch),
                 workers=1, progress=False)
    return seen


@pytest.mark.slow
@pytest.mark.parametrize("encoder", ["flat", "vehicles"])
def test_train_then_simulate_end_to_end(tmp_path, encoder):
    """Either encoder trains and drives SUMO; the rest of the path (workers, the filter, imitation) does not
    depend on the encoder, so it runs with the flat one."""
    cfg, run = trained(tmp_path, f"  state_encoder: {encoder}\n  vehicle_embd: 8\n  vehicle_heads: 2\n")
    outs = []
    for workers in ("1", "2") if encoder == "flat" else ("1",):
        out = tmp_path / f"sim{workers}"
        done = intersect_here("simulate", "--controller", "dt", "--model", str(run), "--scenarios", "6",
                              "--batch", "3", "--workers", workers, "--out", str(out), "--no-progress")
        assert done.returncode == 0, done.stderr
        outs.append((out / "episodes.csv").read_bytes())
    episodes = pd.read_csv(tmp_path / "sim1" / "episodes.csv")
    assert len(episodes) == 6 and (episodes["controller"] == "dt").all()
    assert episodes["max_abs_accel_mps2"].max() <= 1.5 + 1e-9
    if encoder != "flat":
        return
    assert outs[0] == outs[1]  # a batch is fixed by --batch, so results do not depend on the workers
    filtered = tmp_path / "filtered"  # the barely trained model is an adversary for the filter
    done = intersect_here("simulate", "--controller", "dt+filter", "--model", str(run), "--scenarios", "6",
                          "--batch", "3", "--out", str(filtered), "--no-progress")
    assert done.returncode == 0, done.stderr
    behind = pd.read_csv(filtered / "episodes.csv")
    assert not behind["collision"].any() and behind["interventions"].notna().all()
    assert (behind["controller"] == "dt+filter").all()
    if behind["stuck"].any():  # only where the model itself holds a vehicle still, which the filter leaves be
        late = late_commands(run, scenarios=6, batch=3, from_s=100.0)
        assert late and all(out >= min(proposed, 0.0) - 1e-9 for proposed, out in late)
    done = intersect_here("imitation", "--model", str(run), "--config", str(cfg), "--scenarios", "2")
    assert done.returncode == 0, done.stderr
    header, _, row = done.stdout.strip().splitlines()
    values = dict(zip(header.strip("| ").split(" | "), row.strip("| ").split(" | ")))
    assert int(values["steps"]) > 100 and 0 <= float(values["mae_mps2"]) <= 3.0


def test_behaviour_cloning_trains_on_the_same_pipeline_and_drives_sumo(tmp_path):
    from dt.config import BCConfig
    from dt.model import BehaviourCloning
    from dt.train import load_model

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(CONFIG + "bc:\n  history_steps: 4\n  hidden: 16\n  layers: 1\n")
    generate(load_experiment(cfg), tmp_path / "data", episodes=12, workers=1, progress=False)
    run = tmp_path / "bc"
    done = intersect_here("train", "--bc", "--config", str(cfg), "--dataset", str(tmp_path / "data"), "--out",
                          str(run), "--no-progress")
    assert done.returncode == 0, done.stderr
    model, _, info = load_model(run)
    assert info["kind"] == "bc" and isinstance(model, BehaviourCloning)
    assert model.cfg == BCConfig(history_steps=4, hidden=16, layers=1) and info["iterations_done"] == 1
    out = tmp_path / "sim"
    done = intersect_here("simulate", "--controller", "bc", "--model", str(run), "--scenarios", "4",
                          "--batch", "2", "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    episodes = pd.read_csv(out / "episodes.csv")
    assert len(episodes) == 4 and (episodes["controller"] == "bc").all()
    assert episodes["max_abs_accel_mps2"].max() <= 1.5 + 1e-9 and (episodes["steps"] > 10).all()
    # a model of one kind does not drive as the other: one line that names the one it is
    wrong = intersect_here("simulate", "--controller", "dt", "--model", str(run), "--scenarios", "2",
                           "--out", str(tmp_path / "wrong"), "--no-progress")
    assert wrong.returncode == 2 and wrong.stderr.count("\n") == 1 and "a 'bc' model" in wrong.stderr


def test_imitation_of_a_missing_model_is_one_line(tmp_path):
    done = intersect_here("imitation", "--model", str(tmp_path / "none"), "--scenarios", "2")
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "no trained model" in done.stderr


def test_dt_without_a_model_is_one_line(tmp_path):
    done = intersect_here("simulate", "--controller", "dt", "--scenarios", "2", "--out", str(tmp_path), "--no-progress")
    assert done.returncode == 2 and "needs --model" in done.stderr
    done = intersect_here("simulate", "--controller", "dt", "--model", str(tmp_path / "none"), "--scenarios", "2",
                     "--out", str(tmp_path), "--no-progress")
    assert done.returncode == 2 and "no trained model" in done.stderr


@pytest.mark.slow
def test_a_chunk_model_commands_the_weighted_mean_of_what_its_chunks_predicted_for_the_step(tmp_path):
    import numpy as np
    import torch

    from dt.policy import BatchedDT, DTController
    from sumo_bridge.env import EnvConfig, IntersectionEnv
    from sumo_bridge.episode import run_episode
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario

    _, run = trained(tmp_path, "  action_horizon: 4\n  ensemble_age_weight: 0.5\n")
    env, scenario = IntersectionEnv(EnvConfig()), make_scenario("four_way", ScenarioConfig(), "test", 0, 1)

    def drive_and_replay(weight):
        """An episode driven by the model, and every chunk the whole model predicts on its observations."""
        controller = DTController(run)
        controller.batch = BatchedDT(run, None, weight)
        record = run_episode(env, controller, scenario)
        policy = controller.batch
        obs = record.observations[:len(record.actions_mps2)]
        states = torch.cat([policy._inputs([o], [None]) for o in obs])[None]
        rtg = policy.target_return - np.concatenate(([0.0], np.cumsum([o.reward for o in obs[1:]])))
        returns = torch.tensor(rtg, dtype=torch.float32)[None, :, None] / policy.norm.return_scale
        with torch.no_grad():
            chunks = policy.model(returns, states, torch.zeros(1, len(obs), 5), torch.arange(len(obs))[None],
                                  chunk=True)[0].double().numpy()
        return record, obs, chunks

    for weight in (None, -60.0):  # the model's 0.5, and one under which only the newest chunk counts
        record, obs, chunks = drive_and_replay(weight)
        g = 0.5 if weight is None else weight
        apart = 0.0  # how far the weighted mean is from the newest chunk's first step
        for t in range(len(obs)):
            ages = range(min(4, t + 1))
            w = [np.exp(g * age) for age in ages]
            expected = sum(wi * chunks[t - age, age] for wi, age in zip(w, ages)) / sum(w)
            driving = obs[t].status == 1
            # (cached steps against the whole sequence in float32: 1e-4 apart at most over 240 steps)
            assert np.allclose(record.actions_mps2[t][driving], expected[driving], atol=5e-4), (weight, t)
            apart = max(apart, float(np.abs(expected - chunks[t, 0])[driving].max(initial=0.0)))
        assert apart > 0.01 if weight is None else apart < 1e-6
    accels = []
    for weight in ("0.5", "-60"):
        out = tmp_path / f"sim{weight}"
        done = intersect_here("simulate", "--controller", "dt", "--model", str(run), "--scenarios", "2",
                              "--batch", "2", "--ensemble-age-weight", weight, "--trajectories", "--out",
                              str(out), "--no-progress")
        assert done.returncode == 0, done.stderr
        accels.append(pd.read_csv(out / "trajectories.csv")["accel_mps2"].dropna().to_numpy())
    assert len(accels[0]) != len(accels[1]) or not np.allclose(accels[0], accels[1])  # the option reaches the policy


def test_a_model_trained_on_mixed_traffic_learns_from_the_human_flags_and_reads_them_in_rollouts(tmp_path):
    import torch

    from dt.policy import BatchedDT
    from sumo_bridge.types import Observation

    _, run = trained(tmp_path, "scenario:\n  human_share: 0.5\n  human_sigma: 0.5\n")
    policy = BatchedDT(run)
    assert torch.count_nonzero(policy.model.human.weight) > 0
    zeros = (0.0,) * 5
    obs = [Observation(0.0, zeros, zeros, zeros, zeros, zeros * 2, zeros, (1,) * 5, human=flags)
           for flags in ((False,) * 5, (True, False, False, True, False))]
    inputs = policy._inputs(obs, [{"vehicles": list(range(5))}] * 2)
    assert inputs.shape == (2, 55) and inputs[:, 50:].tolist() == [[0] * 5, [1, 0, 0, 1, 0]]
    assert torch.equal(inputs[0, :50], inputs[1, :50])
    out = tmp_path / "sim"
    done = intersect_here("simulate", "--controller", "dt", "--model", str(run), "--scenarios", "4",
                          "--batch", "2", "--human-share", "0.5", "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert pd.read_csv(out / "episodes.csv")["humans"].sum() > 0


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
