"""Rollouts of a trained Decision Transformer (the paper's Algorithm 2) as a controller.

The return-to-go starts at a target (by default the mean return of the training episodes) and falls by
each observed reward; every step the last K (return-to-go, state, action) steps go through the model
and the prediction read from the newest state token is the acceleration of every slot.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dt.model import state_features
from dt.train import load_model
from sumo_bridge.errors import ConfigError
from sumo_bridge.types import EpisodeContext, Observation

_MODELS: dict[str, tuple] = {}
"""Models loaded in this process, by path: each worker reads a model file once."""


def _model(model_path: str | Path) -> tuple:
    key = str(Path(model_path).resolve())
    if key not in _MODELS:
        _MODELS[key] = load_model(model_path)
    return _MODELS[key]


class BatchedDT:
    """The policy for many episodes at once: one forward pass per step for all of them.

    Windows shorter than K (an episode's first steps) are padded at the end; under the causal mask the
    padding cannot reach the real positions, and each row's action is read at its last real step.
    """

    def __init__(self, model_path: str | Path, target_return: float | None = None) -> None:
        self.model, self.norm, self.info = _model(model_path)
        self.k = self.model.cfg.context_k
        self.target_return = self.norm.target_return if target_return is None else float(target_return)
        self.slots: dict[int, dict] = {}

    def reset_slot(self, slot: int, context: EpisodeContext) -> None:
        n = len(context.scenario.vehicles)
        if n != self.model.cfg.n_slots:
            raise ConfigError(f"the model has {self.model.cfg.n_slots} vehicle slots, the scenario {n} vehicles")
        self.slots[slot] = {"returns": [], "states": [], "actions": [], "rtg": self.target_return}

    @torch.inference_mode()
    def act_batch(self, slots: list[int], observations: list[Observation]) -> list[np.ndarray]:
        m, norm, k_max = self.model, self.norm, self.k
        n = m.cfg.n_slots
        states_np = np.stack([o.state for o in observations])
        status_np = np.stack([o.status for o in observations])
        feats = norm.states(state_features(torch.from_numpy(states_np), torch.from_numpy(status_np)))
        b = len(slots)
        returns = torch.zeros(b, k_max, 1)
        states = torch.zeros(b, k_max, m.cfg.state_dim)
        actions = torch.zeros(b, k_max, n)
        timesteps = torch.zeros(b, k_max, dtype=torch.long)
        last = []
        for row, (slot, obs) in enumerate(zip(slots, observations)):
            h = self.slots[slot]
            if h["states"]:
                h["rtg"] -= obs.reward
            h["states"].append(feats[row])
            h["returns"].append(h["rtg"] / norm.return_scale)
            h["actions"].append(torch.zeros(n))
            k = min(k_max, len(h["states"]))
            t0 = len(h["states"]) - k
            returns[row, :k, 0] = torch.tensor(h["returns"][t0:])
            states[row, :k] = torch.stack(h["states"][t0:])
            actions[row, :k] = torch.stack(h["actions"][t0:])
            timesteps[row, :k] = torch.arange(t0, t0 + k)
            last.append(k - 1)
        pred = m(returns, states, actions, timesteps)[torch.arange(b), torch.tensor(last)]  # (B, n)
        out = []
        for row, slot in enumerate(slots):
            self.slots[slot]["actions"][-1] = pred[row]
            out.append(pred[row].numpy().astype(float))
        return out


class DTController:
    """The same policy behind the one-episode controller interface (a batch of one)."""

    name = "dt"
    drives = True
    junction_type = "priority"

    def __init__(self, model_path: str | Path, target_return: float | None = None) -> None:
        self.batch = BatchedDT(model_path, target_return)

    def reset(self, context: EpisodeContext) -> None:
        self.batch.reset_slot(0, context)

    def act(self, obs: Observation) -> np.ndarray:
        return self.batch.act_batch([0], [obs])[0]
