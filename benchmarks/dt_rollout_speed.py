"""Decision Transformer rollout throughput: episodes/s of `intersect simulate --controller dt` for 100
episodes, with the key/value cache against recomputing the whole K-step window every step, in one run.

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

from dt.policy import BatchedDT


class RecomputedDT(BatchedDT):
    """The policy without the cache: every step feeds the last K steps through the whole model."""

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
        returns, states = torch.zeros(b, n, 1), torch.zeros(b, n, m.cfg.state_dim)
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
        pred = m(returns, states, actions, timesteps)[torch.arange(b), torch.tensor(last)]
        out = []
        for row, (h, obs) in enumerate(zip(rows, observations)):
            h["actions"][-1], h["t"] = pred[row], h["t"] + 1
            out.append(pred[row, :len(obs.status_codes)].numpy().astype(float))
        return out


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
    seconds = {"kv cache": 0.0, "recomputed window": 0.0}
    for _ in range(args.rounds):
        for name, policy in (("kv cache", BatchedDT), ("recomputed window", RecomputedDT)):
            start = time.perf_counter()
            with ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx) as pool:
                list(pool.map(play, [model] * len(chunks), chunks, [policy] * len(chunks)))
            seconds[name] += time.perf_counter() - start
    n = args.rounds * args.episodes
    print(f"{args.episodes} episodes, {args.workers} workers x batch {batch}, model {model}")
    for name, s in seconds.items():
        print(f"{name:18s} {n / s:7.1f} episodes/s  ({s / args.rounds:.1f} s per {args.episodes} episodes)")
    print(f"ratio kv cache / recomputed: {seconds['recomputed window'] / seconds['kv cache']:.2f}")


if __name__ == "__main__":
    main()
