"""What describes a model and its training without torch: the configs of the Decision Transformer, the
behaviour-cloning MLP and training, the model kinds, and a model folder's layout.

The command line, the experiment configs and the worker processes that drive no model import this
module alone, so they start without loading torch.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from sumo_bridge.errors import ConfigError

DT_KIND, BC_KIND = "dt", "bc"
"""A saved model's `kind`: the Decision Transformer or the behaviour-cloning MLP."""
FEATURES_PER_SLOT = 10
"""The paper's 6 state values, the route position, and a one-hot status (waiting, driving, left),
normalised. A model's state input is these for every slot, then one human flag per slot (`with_humans`)."""


@dataclass(frozen=True)
class DTConfig:
    """Model size and inputs; the paper's is context_k=30, n_layer=12, n_head=8, n_embd=128."""

    context_k: int = 20
    """Time steps each token attends over (3 tokens each)."""
    n_layer: int = 3
    n_head: int = 4
    n_embd: int = 128
    dropout: float = 0.1
    max_ep_len: int = 1500
    """Largest time step index the timestep embedding knows (150 s at 0.1 s)."""
    n_slots: int = 5
    """Vehicle slots in a state; an action is one acceleration per slot."""
    accel_limit_mps2: float = 1.5
    past_actions: bool = True
    """False: the action tokens keep their place but carry no acceleration (only their timestep), so
    the model cannot predict an action by copying the previous one (a model that copies continues a
    braking but never begins one; docs/findings.md)."""

    state_encoder: str = "flat"
    """How a state becomes its token. 'flat': one linear map of every slot's features at once (the
    paper's). 'vehicles': each slot's features are embedded alike and pass through `vehicle_layers`
    attention blocks in which the slots of one step attend to each other (shared weights, no order
    among slots); the state token embeds their mean, and each slot's acceleration is read from the
    state token's output together with that slot's own encoding. A rule learned for one pair of slots
    then holds for every pair (docs/findings.md compares the two)."""
    vehicle_layers: int = 2
    vehicle_embd: int = 64
    vehicle_heads: int = 4
    action_horizon: int = 1
    """Steps of accelerations read from each state token: the model is trained to predict those of
    steps t .. t+H-1 (an action chunk, every step of it in the loss). 1 is the paper's: the next
    action only."""
    ensemble_age_weight: float = 0.3
    """With action_horizon > 1 a rollout commands, at step t, a weighted mean of what each of the last
    H chunks predicted for step t; the prediction made `age` steps earlier weighs
    exp(ensemble_age_weight * age), so > 0 favours the older ones and 0 is a plain mean (per step).
    docs/findings.md has how the weight was chosen."""

    def __post_init__(self) -> None:
        if self.action_horizon < 1:
            raise ConfigError(f"model.action_horizon must be >= 1, got {self.action_horizon}")
        if not math.isfinite(self.ensemble_age_weight):
            raise ConfigError(f"model.ensemble_age_weight must be a number, got {self.ensemble_age_weight}")
        if self.state_encoder not in ("flat", "vehicles"):
            raise ConfigError(f"model.state_encoder must be flat or vehicles, got '{self.state_encoder}'")
        for name in ("vehicle_layers", "vehicle_embd", "vehicle_heads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        if self.vehicle_embd % self.vehicle_heads:
            raise ConfigError(f"model.vehicle_embd ({self.vehicle_embd}) must be a multiple of "
                              f"model.vehicle_heads ({self.vehicle_heads})")
        for name in ("context_k", "n_layer", "n_head", "n_embd", "max_ep_len", "n_slots"):
            if getattr(self, name) < 1:
                raise ConfigError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_embd % self.n_head:
            raise ConfigError(f"model.n_embd ({self.n_embd}) must be a multiple of model.n_head ({self.n_head})")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"model.dropout must be in [0, 1), got {self.dropout}")

    @property
    def state_dim(self) -> int:
        """Normalised features of a state (the normaliser's width)."""
        return self.n_slots * FEATURES_PER_SLOT

    @property
    def input_dim(self) -> int:
        """A state as the model reads it: the features, then a human flag per slot (`with_humans`)."""
        return self.state_dim + self.n_slots


@dataclass(frozen=True)
class BCConfig:
    """The behaviour-cloning MLP: `history_steps` states in, one acceleration per slot out."""

    history_steps: int = 10
    """States of the steps t-H+1 .. t the MLP sees (zeros before an episode's first)."""
    hidden: int = 256
    layers: int = 3
    """Hidden layers of `hidden` units each (GELU)."""
    dropout: float = 0.1
    n_slots: int = 5
    accel_limit_mps2: float = 1.5

    def __post_init__(self) -> None:
        for name in ("history_steps", "hidden", "layers", "n_slots"):
            if getattr(self, name) < 1:
                raise ConfigError(f"bc.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"bc.dropout must be in [0, 1), got {self.dropout}")

    # What training and rollouts read of a model's config, with the meaning they have for the DT.
    context_k = property(lambda self: self.history_steps)
    action_horizon = 1
    ensemble_age_weight = 0.0

    state_dim = DTConfig.state_dim
    input_dim = DTConfig.input_dim


MAX_BATCH = 65_536
"""Windows per training batch at most: a batch is built in memory at once."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation; the paper trains 50 iterations x 10,000 steps."""

    iterations: int = 10
    """A finished or interrupted run may be continued with a larger count (same weights as a run that
    asked for it from the start)."""
    steps_per_iteration: int = 500
    batch_size: int = 64
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    grad_clip: float = 0.25
    seed: int = 0
    return_scale: float = 1000.0
    """Returns-to-go are divided by this before they enter the model."""
    device: str = "auto"
    """'auto' (CUDA with bf16 autocast when present, else CPU), 'cpu' or 'cuda'."""
    torch_threads: int = 0
    """CPU threads for torch; 0 leaves torch's default."""
    normalisation_episodes: int = 2000
    """State statistics come from the first this-many episodes of the dataset."""
    sequence_steps: int = 0
    """Steps per training sequence; 0: twice the model's context. The sliding-window attention makes a
    sequence longer than the context train every position of it, each with its own window."""
    change_weight: float = 1.0
    """Loss weight of the (step, slot) entries where the expert's acceleration changes by more than
    0.3 m/s^2 from its previous step: the decisions (start braking, start accelerating) that copying the
    recent past cannot predict. 1: every entry alike."""
    precision: str = "auto"
    """'auto' (bf16 autocast on CUDA, and on a CPU with bf16 instructions; float32 otherwise), 'bf16'
    or 'fp32'. Rollouts always run in float32."""

    def __post_init__(self) -> None:
        for name in ("iterations", "steps_per_iteration", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.batch_size > MAX_BATCH:
            raise ConfigError(f"train.batch_size must be at most {MAX_BATCH:,} (a batch is built in memory), "
                              f"got {self.batch_size:,}")
        if self.learning_rate <= 0 or self.return_scale <= 0 or self.grad_clip <= 0:
            raise ConfigError("train.learning_rate, train.return_scale and train.grad_clip must be > 0")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"train.device must be auto, cpu or cuda, got '{self.device}'")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ConfigError(f"train.precision must be auto, bf16 or fp32, got '{self.precision}'")
        if self.change_weight < 1:
            raise ConfigError(f"train.change_weight must be >= 1, got {self.change_weight}")
        if self.sequence_steps < 0:
            raise ConfigError(f"train.sequence_steps must be >= 0, got {self.sequence_steps}")


def window_steps(model_cfg: DTConfig, cfg: TrainConfig) -> int:
    """Steps per training window: the sequence fed to the model and the action_horizon - 1 steps after
    it whose actions end its last chunks."""
    return (cfg.sequence_steps or 2 * model_cfg.context_k) + model_cfg.action_horizon - 1


def copy_model(source: Path, dest: Path, target_return: float | None = None) -> None:
    """Copy the model of a checkpoint folder (weights and model.json, not the optimiser) to `dest`,
    replacing what is there, with `target_return` as its rollouts' default initial return-to-go if
    given; a copy interrupted half-way is never found at `dest`."""
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in ("model.json", "model.safetensors"):
        shutil.copy(source / name, tmp / name)
    if target_return is not None:
        meta = json.loads((tmp / "model.json").read_text())
        meta["normaliser"]["target_return"] = float(target_return)
        (tmp / "model.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)


def model_folder(path: Path | str) -> Path:
    """The folder of a run's model: `selected/` when a model was chosen among its iterations, else
    `checkpoint/` (the last iteration's); a path that is neither a run is taken as a model folder."""
    path = Path(path)
    for name in ("selected", "checkpoint"):
        if (path / name / "model.json").is_file():
            return path / name
    return path / "checkpoint" if (path / "checkpoint").is_dir() else path
