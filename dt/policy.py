"""Rollouts of a trained Decision Transformer (the paper's Algorithm 2) as a controller, and of the
behaviour-cloning MLP through the same policy.

The return-to-go starts at a target (by default the mean return of the training episodes) and falls by
each observed reward; every step the new tokens go through the model, attending over the cached last K
steps, and the prediction read from the newest state token is the acceleration of every slot. The MLP
ignores the return and sees its cached last states.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dt.config import BC_KIND, DT_KIND, model_folder
from dt.model import state_features, with_humans
from dt.train import load_model
from sumo_bridge.errors import ConfigError, SimulationError
from sumo_bridge.types import DRIVING, LEFT, EpisodeContext, Observation, stacked_states

_MODELS: dict[tuple[str, int], tuple] = {}
"""Models loaded in this process, by path and weights file time: each worker reads a model file once,
and a checkpoint replaced since (training goes on: DAgger) is read again."""


def _model(model_path: str | Path) -> tuple:
    path = Path(model_path).resolve()
    weights = model_folder(path) / "model.safetensors"
    key = (str(path), weights.stat().st_mtime_ns if weights.is_file() else -1)
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = load_model(model_path)
    return _MODELS[key]


class BatchedDT:
    """The policy for many episodes at once: one forward pass per step for all of them.

    Each episode slot keeps the keys and values of its last K steps (a `KVCache`), so a step feeds only
    its three new tokens (the previous action, the return-to-go, the state) through the model; with the
    model's sliding-window attention that is exactly the model run on the whole episode so far. A model
    with action chunks (action_horizon > 1) commands the weighted mean of what its last H chunks
    predicted for the step (temporal ensembling; `ensemble_age_weight` overrides the model's weights).
    """

    def __init__(self, model_path: str | Path, target_return: float | None = None,
                 ensemble_age_weight: float | None = None) -> None:
        self.model, self.norm, self.info = _model(model_path)
        self.target_return = self.norm.target_return if target_return is None else float(target_return)
        self.cache = None
        """The model's per-episode memory (`KVCache`, or `StateCache` for the MLP), grown on demand."""
        self.slots: dict[int, dict] = {}
        cfg = self.model.cfg
        g = cfg.ensemble_age_weight if ensemble_age_weight is None else float(ensemble_age_weight)
        age = g * torch.arange(cfg.action_horizon, dtype=torch.float64)
        self.chunk_weights = torch.exp(age - age.max()).float()
        """Weight of chunk step j: the prediction for step t + j made at step t (`j` steps old then)."""
        self.planned = torch.zeros(0, cfg.action_horizon, cfg.n_slots)
        self.planned_weight = torch.zeros(0, cfg.action_horizon, cfg.n_slots)
        """Per cache row, the weighted sums of the predictions for steps t .. t+H-1 and their weights."""

    def reset_slot(self, slot: int, context: EpisodeContext) -> None:
        cfg = self.model.cfg
        n = len(context.scenario.vehicles)
        if n > cfg.n_slots and not context.continuous:
            raise ConfigError(f"the model has {cfg.n_slots} vehicle slots, the scenario {n} vehicles")
        if self.cache is None or slot >= self.cache.rows:
            self._grow(slot + 1)
        self.cache.clear(slot)
        self.planned[slot], self.planned_weight[slot] = 0.0, 0.0
        self.slots[slot] = {"t": 0, "row": slot, "rtg": self.target_return, "action": torch.zeros(cfg.n_slots),
                            "vehicles": list(range(n)) if n <= cfg.n_slots else [-1] * cfg.n_slots}

    def _grow(self, slots: int) -> None:
        rows = max(slots, 1)
        grown = torch.zeros(rows, *self.planned.shape[1:]), torch.zeros(rows, *self.planned.shape[1:])
        grown[0][:len(self.planned)], grown[1][:len(self.planned)] = self.planned, self.planned_weight
        self.planned, self.planned_weight = grown
        old, self.cache = self.cache, self.model.new_cache(rows)
        if old is not None:
            self.cache.take(old)

    def _inputs(self, observations: list[Observation], hist: list[dict]) -> torch.Tensor:
        """Model inputs (b, input_dim): normalised features, then human flags. Slot k shows vehicle
        h["vehicles"][k]; a slot without one (a scenario with fewer vehicles than slots, or a free slot
        in continuous flow) shows a vehicle that has left (zeros, status 'left', not human)."""
        b, n_slots = len(observations), self.model.cfg.n_slots
        if all(len(o.status_codes) == n_slots for o in observations):  # one vehicle per slot
            feats = state_features(torch.from_numpy(stacked_states(observations)),
                                   torch.tensor([o.status_codes for o in observations]),
                                   torch.tensor([o.route_pos for o in observations], dtype=torch.float64))
            return with_humans(self.norm.states(feats).float(), torch.tensor([o.human for o in observations]))
        states = np.zeros((b, n_slots, 6))
        status = np.full((b, n_slots), LEFT, dtype=np.int8)
        route_pos = np.zeros((b, n_slots))
        humans = np.zeros((b, n_slots))
        for row, (o, h) in enumerate(zip(observations, hist)):
            if len(o.status_codes) > n_slots:
                before = list(h["vehicles"])
                _assign_slots(h["vehicles"], o.status_codes)
                for k in np.flatnonzero(np.array(before) != np.array(h["vehicles"])):
                    # what the chunks planned for the slot's last vehicle is not the new one's
                    self.planned[h["row"], :, k], self.planned_weight[h["row"], :, k] = 0.0, 0.0
            which = np.array(h["vehicles"])
            used = np.flatnonzero(which >= 0)
            idx = which[used]
            states[row, used], status[row, used], route_pos[row, used] = o.state[idx], o.status[idx], o.route_pos_m[idx]
            humans[row, used] = np.asarray(o.human)[idx]
        feats = state_features(torch.from_numpy(states), torch.from_numpy(status), torch.from_numpy(route_pos))
        return with_humans(self.norm.states(feats).float(), torch.from_numpy(humans))

    def _ensemble(self, rows: torch.Tensor, chunk: torch.Tensor) -> torch.Tensor:
        planned, weight, action = _ensemble_rows(self.planned[rows], self.planned_weight[rows], chunk,
                                                 self.chunk_weights)
        self.planned[rows], self.planned_weight[rows] = planned, weight
        return action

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
        rows = torch.tensor(slots, dtype=torch.long)
        if self.model.cfg.action_horizon == 1:
            pred = self.model.step(self.cache, rows, returns, states, prev, t)
        else:
            pred = self._ensemble(rows, self.model.step(self.cache, rows, returns, states, prev, t, chunk=True))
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


def _ensemble_rows(planned: torch.Tensor, weight: torch.Tensor, chunk: torch.Tensor,
                   chunk_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of temporal ensembling: drop the step commanded last, add the new chunks (b, H, n_slots)
    with their weights, and command the weighted mean for the current step."""
    w = chunk_weights[:, None]
    planned = torch.cat([planned[:, 1:], torch.zeros_like(planned[:, :1])], dim=1) + chunk * w
    weight = torch.cat([weight[:, 1:], torch.zeros_like(weight[:, :1])], dim=1) + w
    return planned, weight, planned[:, 0] / weight[:, 0]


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
    needs_model = True
    model_kind = DT_KIND
    """The kind of trained model it is built from (`dt.model.MODEL_KINDS`)."""
    batched = True
    """`simulate` plays its episodes many at a time through `BatchedDT`, one forward pass for all."""
    junction_type = "priority"

    def __init__(self, model_path: str | Path, target_return: float | None = None) -> None:
        self.batch = BatchedDT(model_path, target_return)
        check_kind(self.batch.info, self.model_kind, model_path)
        self.max_vehicles = self.batch.model.cfg.n_slots
        """Its model's vehicle slots (the class says any number: it is known once the model is)."""

    def reset(self, context: EpisodeContext) -> None:
        self.batch.reset_slot(0, context)

    def act(self, obs: Observation) -> np.ndarray:
        return self.batch.act_batch([0], [obs])[0]


class BCController(DTController):
    """Behaviour cloning: the MLP of a run's `bc` model, through the same policy."""

    name = "bc"
    model_kind = BC_KIND


def check_kind(info: dict, kind: str, model_path: str | Path) -> None:
    """A model of the kind a controller drives with, or one line naming the one it is."""
    found = info.get("kind", DT_KIND)
    if found != kind:
        raise ConfigError(f"the model at {model_path} is a '{found}' model, not a '{kind}' one "
                          f"(use --controller {found})")
