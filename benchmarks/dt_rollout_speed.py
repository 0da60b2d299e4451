"""Decision Transformer rollout throughput: episodes/s of `intersect simulate --controller dt` for 100
episodes, with the key/value cache as it is, as it was before its step was rewritten (torch's fused
attention kernel on keys stored untransposed, all three new tokens through the last block, states
stacked per observation: kept here), and recomputing the whole K-step window every step, in one run.

Usage: python benchmarks/dt_rollout_speed.py [--model RUN_DIR] [--config experiments/dt_cpu.yaml]
                                             [--episodes 100] [--workers 2] [--rounds 2]

Without --model a freshly initialised model of the config's size is used (speed does not depend on
the weights; an untrained one may keep episodes running longer). Each side plays the same scenarios
with the same batching (episodes / workers per batch, one SUMO worker process per batch, one torch
thread each, as `intersect simulate` does); wall time counts everything, worker start-up included.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dt.policy import BatchedDT


class RecomputedDT(BatchedDT):
    """The policy without the cache: every step feeds the last K steps through the whole model. Not
    the same numbers: there the older tokens of the window see only the window, in the cache each saw
    its own K steps."""

    def reset_slot(self, slot, context) -> None:
        super().reset_slot(slot, context)
        self.slots[slot].update(returns=[], states=[], actions=[])

    @torch.inference_mode()
    def act_batch(self, slots, observations):
        m, k = self.model, self.model.cfg.context_k
        feats = self._inputs(observations, [self.slots[s] for s in slots])
        rows = []
        for row, (slot, obs) in enumerate(zip(slots, observations)):
            h = self.slots[slot]
            if h["t"] > 0:
                h["rtg"] -= obs.reward
            h["states"].append(feats[row])
            h["returns"].append(h["rtg"] / self.norm.return_scale)
            h["actions"].append(torch.zeros(m.cfg.n_slots))
            rows.append(h)
        n = min(k, max(len(h["states"]) for h in rows))
        b = len(rows)
        returns, states = torch.zeros(b, n, 1), torch.zeros(b, n, m.cfg.input_dim)
        actions, timesteps = torch.zeros(b, n, m.cfg.n_slots), torch.zeros(b, n, dtype=torch.long)
        last = []
        for row, h in enumerate(rows):
            w = min(n, len(h["states"]))
            t0 = len(h["states"]) - w
            returns[row, :w, 0] = torch.tensor(h["returns"][t0:])
            states[row, :w] = torch.stack(h["states"][t0:])
            actions[row, :w] = torch.stack(h["actions"][t0:])
            timesteps[row, :w] = torch.arange(t0, t0 + w)
            last.append(w - 1)
        chunks = m(returns, states, actions, timesteps, chunk=True)[torch.arange(b), torch.tensor(last)]
        pred = self._ensemble(torch.tensor(slots), chunks) if m.cfg.action_horizon > 1 else chunks[:, 0]
        out = []
        for row, (h, obs) in enumerate(zip(rows, observations)):
            h["actions"][-1], h["t"] = pred[row], h["t"] + 1
            out.append(pred[row, :len(obs.status_codes)].numpy().astype(float))
        return out


class _FusedStep:
    """The model's cached step as it was: scaled_dot_product_attention on keys (slots, nh, M, hs)."""

    def __init__(self, model) -> None:
        self.model, self.cfg = model, model.cfg

    def step(self, cache, rows, returns, states, prev_actions, t, chunk=False):
        m = self.model
        x, vehicles, mask, pos, every_row = m.step_tokens(cache, rows, returns, states, prev_actions, t)
        for block, keys, values in zip(m.blocks, cache.keys, cache.values):
            attn, h = block.attn, block.ln1(x)
            b, n, c = h.shape
            q, k, v = attn.qkv(h).split(c, dim=2)
            shape = (b, n, attn.n_head, c // attn.n_head)
            keys[rows[:, None], :, pos], values[rows[:, None], :, pos] = k.view(shape), v.view(shape)
            past_k, past_v = (keys, values) if every_row else (keys[rows], values[rows])
            y = F.scaled_dot_product_attention(q.view(shape).transpose(1, 2), past_k, past_v, attn_mask=mask)
            x = x + attn.proj(y.transpose(1, 2).reshape(b, n, c))
            x = x + block.out(F.gelu(block.fc(block.ln2(x))))
        return m._head(x[:, 2], vehicles, chunk)


class FusedStepDT(BatchedDT):
    """The cached policy as it was (see the module docstring)."""

    def __init__(self, model_path) -> None:
        super().__init__(model_path)
        self.model = _FusedStep(self.model)

    def _grow(self, slots: int) -> None:
        if self.cache is not None:  # back to the layout the parent class copies from
            self.cache.keys = [k.transpose(-2, -1) for k in self.cache.keys]
        super()._grow(slots)
        self.cache.keys = [k.transpose(-2, -1).contiguous() for k in self.cache.keys]  # (slots, nh, M, hs)

    def _inputs(self, observations, hist):
        if any(len(o.status_codes) != self.model.cfg.n_slots for o in observations):
            return super()._inputs(observations, hist)
        from dt.model import state_features, with_humans

        feats = state_features(torch.from_numpy(np.stack([o.state for o in observations])),
                               torch.from_numpy(np.stack([o.status for o in observations])),
                               torch.from_numpy(np.stack([o.route_pos_m for o in observations])))
        return with_humans(self.norm.states(feats).float(), torch.tensor([o.human for o in observations]))


def fresh_model(config: str, folder: Path) -> Path:
    """A run folder holding an untrained model of the config's size."""
    from dataclasses import asdict

    from dt.model import DecisionTransformer
    from dt.train import Normaliser
    from experiments.config import load_experiment
    from safetensors.torch import save_file
    import json

    cfg = load_experiment(config).model
    torch.manual_seed(0)
    model = DecisionTransformer(cfg)
    ck = folder / "checkpoint"
    ck.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, ck / "model.safetensors")
    norm = Normaliser(np.zeros(cfg.state_dim), np.ones(cfg.state_dim), 1000.0, 690.0)
    (ck / "model.json").write_text(json.dumps({"model": asdict(cfg), "normaliser": norm.to_json()}))
    return folder


def play(model: str, indices: list[int], policy_cls) -> list[bool]:
    """One worker: its scenarios as one batch on a tiled net; returns the collision flags."""
    from sumo_bridge.batch import TiledEnvs, run_batched
    from sumo_bridge.env import EnvConfig
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario

    torch.set_num_threads(1)
    scenarios = [make_scenario("four_way", ScenarioConfig(), "test", 0, i) for i in indices]
    records = run_batched(TiledEnvs(EnvConfig(), len(indices)), policy_cls(model), scenarios)
    return [bool(r.metrics["collision"]) for r in records]


def main() -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", default=None)
    p.add_argument("--config", default="experiments/dt_cpu.yaml")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    tmp = tempfile.TemporaryDirectory()
    model = args.model or str(fresh_model(args.config, Path(tmp.name) / "run"))
    batch = -(-args.episodes // args.workers)
    chunks = [list(range(k, min(k + batch, args.episodes))) for k in range(0, args.episodes, batch)]
    ctx = multiprocessing.get_context("spawn")
    sides = {"kv cache": BatchedDT, "kv cache as before": FusedStepDT, "recomputed window": RecomputedDT}
    seconds = dict.fromkeys(sides, 0.0)
    collided = {}
    for _ in range(args.rounds):
        for name, policy in sides.items():
            start = time.perf_counter()
            with ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx) as pool:
                flags = list(pool.map(play, [model] * len(chunks), chunks, [policy] * len(chunks)))
            seconds[name] += time.perf_counter() - start
            collided[name] = [f for chunk in flags for f in chunk]
    n = args.rounds * args.episodes
    print(f"{args.episodes} episodes, {args.workers} workers x batch {batch}, model {model}")
    for name, s in seconds.items():
        print(f"{name:18s} {n / s:7.1f} episodes/s  ({s / args.rounds:.1f} s per {args.episodes} episodes; "
              f"{sum(collided[name])} collisions)")
    print(f"ratio kv cache / as before: {seconds['kv cache as before'] / seconds['kv cache']:.2f}; "
          f"/ recomputed: {seconds['recomputed window'] / seconds['kv cache']:.2f}")
    same = collided["kv cache as before"] == collided["kv cache"]
    print(f"the cache as it is and as before collided in the same episodes: {'yes' if same else 'no'}")


if __name__ == "__main__":
    main()
