"""Rollouts of a trained Decision Transformer (the paper's Algorithm 2) as a controller.

The return-to-go starts at a target (by default the mean return of the training episodes) and falls by
each observed reward; every step the new tokens go through the model, attending over the cached last K
steps, and the prediction read from the newest state token is the acceleration of every slot.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dt.model import KVCache, state_features
from dt.train import load_model
from sumo_bridge.errors import ConfigError, SimulationError
from sumo_bridge.types import DRIVING, LEFT, EpisodeContext, Observation

_MODELS: dict[tuple[str, int], tuple] = {}
"""Models loaded in this process, by path and weights file time: each worker reads a model file once,
and a checkpoint replaced since (training goes on: DAgger) is read again."""


def _model(model_path: str | Path) -> tuple:
    path = Path(model_path).resolve()
    weights = (path / "checkpoint" if (path / "checkpoint").is_dir() else path) / "model.safetensors"
    key = (str(path), weights.stat().st_mtime_ns if weights.is_file() else -1)
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = load_model(model_path)
    return _MODELS[key]


class BatchedDT:
    """The policy for many episodes at once: one forward pass per step for all of them.

    Each episode slot keeps the keys and values of its last K steps (a `KVCache`), so a step feeds only
    its three new tokens (the previous action, the return-to-go, the state) through the model; with the
    model's sliding-window attention that is exactly the model run on the whole episode so far.
    """

    def __init__(self, model_path: str | Path, target_return: float | None = None) -> None:
        self.model, self.norm, self.info = _model(model_path)
        self.target_return = self.norm.target_return if target_return is None else float(target_return)
        self.cache: KVCache | None = None
        self.slots: dict[int, dict] = {}

    def reset_slot(self, slot: int, context: EpisodeContext) -> None:
        cfg = self.model.cfg
        n = len(context.scenario.vehicles)
        if n > cfg.n_slots and not context.continuous:
            raise ConfigError(f"the model has {cfg.n_slots} vehicle slots, the scenario {n} vehicles")
        if self.cache is None or slot >= self.cache.rows:
            self._grow(slot + 1)
        self.cache.clear(slot)
        self.slots[slot] = {"t": 0, "rtg": self.target_return, "action": torch.zeros(cfg.n_slots),
                            "vehicles": list(range(n)) if n <= cfg.n_slots else [-1] * cfg.n_slots}

    def _grow(self, slots: int) -> None:
        old, self.cache = self.cache, KVCache(self.model.cfg, max(slots, 1))
        if old is not None:
            n = old.rows
            self.cache.index[:n] = old.index
            for new_layer, old_layer in zip(self.cache.keys + self.cache.values, old.keys + old.values):
                new_layer[:n] = old_layer

    def _inputs(self, observations: list[Observation], hist: list[dict]) -> torch.Tensor:
        """Normalised model inputs (b, state_dim). Slot k shows vehicle h["vehicles"][k]; a slot without
        one (a scenario with fewer vehicles than slots, or a free slot in continuous flow) shows a
        vehicle that has left (zeros, status 'left')."""
        b, n_slots = len(observations), self.model.cfg.n_slots
        if all(len(o.status_codes) == n_slots for o in observations):  # one vehicle per slot
            feats = state_features(torch.from_numpy(np.stack([o.state for o in observations])),
                                   torch.from_numpy(np.stack([o.status for o in observations])),
                                   torch.from_numpy(np.stack([o.route_pos_m for o in observations])))
            return self.norm.states(feats).float()
        states = np.zeros((b, n_slots, 6))
        status = np.full((b, n_slots), LEFT, dtype=np.int8)
        route_pos = np.zeros((b, n_slots))
        for row, (o, h) in enumerate(zip(observations, hist)):
            if len(o.status_codes) > n_slots:
                _assign_slots(h["vehicles"], o.status_codes)
            which = np.array(h["vehicles"])
            used = np.flatnonzero(which >= 0)
            idx = which[used]
            states[row, used], status[row, used], route_pos[row, used] = o.state[idx], o.status[idx], o.route_pos_m[idx]
        feats = state_features(torch.from_numpy(states), torch.from_numpy(status), torch.from_numpy(route_pos))
        return self.norm.states(feats).float()

    @torch.inference_mode()
    def act_batch(self, slots: list[int], observations: list[Observation]) -> list[np.ndarray]:
        norm = self.norm
        hist = [self.slots[s] for s in slots]
        states = self._inputs(observations, hist)
        for h, obs in zip(hist, observations):
            if h["t"] > 0:
                h["rtg"] -= obs.reward
        returns = torch.tensor([[h["rtg"] / norm.return_scale] for h in hist], dtype=torch.float32)
        prev = torch.stack([h["action"] for h in hist])
        t = torch.tensor([h["t"] for h in hist], dtype=torch.long)
        pred = self.model.step(self.cache, torch.tensor(slots, dtype=torch.long), returns, states, prev, t)
        out = []
        pred_np = pred.numpy().astype(float)
        for row, (h, obs) in enumerate(zip(hist, observations)):
            h["action"], h["t"] = pred[row], h["t"] + 1
            which = h["vehicles"]
            if len(obs.status_codes) == pred_np.shape[1]:  # one vehicle per slot
                out.append(pred_np[row])
                continue
            accel = np.zeros(len(obs.status_codes))
            for k, i in enumerate(which):
                if i >= 0:
                    accel[i] = pred_np[row, k]
            out.append(accel)
        return out


def _assign_slots(vehicles: list[int], status: tuple) -> None:
    """Continuous flow: a slot is freed when its vehicle leaves, and a vehicle that starts driving takes
    the lowest free slot."""
    for k, i in enumerate(vehicles):
        if i >= 0 and status[i] != DRIVING:
            vehicles[k] = -1
    held = set(vehicles)
    for i, st in enumerate(status):
        if st == DRIVING and i not in held:
            if -1 not in vehicles:
                raise SimulationError(f"more vehicles are driving than the model has slots ({len(vehicles)}); "
                                      f"limit env.max_in_area to it")
            vehicles[vehicles.index(-1)] = i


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
