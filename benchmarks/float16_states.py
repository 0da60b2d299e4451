"""Would float16 storage lose anything the model sees? Training on a dataset as stored and with its
states, route positions and actions rounded through float16, the same seeds, alternated.

Usage: python benchmarks/float16_states.py --dataset DIR [--config experiments/quick.yaml] [--steps N]
                                           [--seeds 0 1 2]

Prints per seed the mean loss of the last 100 steps both ways and their ratio, the rounding's largest
and mean error per array, and the bytes per episode of the dataset now and with those arrays (and
the final states) in float16. The format itself is unchanged: the rounding is applied to each batch.
"""
from __future__ import annotations

import argparse
import csv
import shutil
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from dt.dataset import Dataset
from dt.train import train
from experiments.config import load_experiment

HALVED = ("states", "route_pos", "actions")
"""The float32 arrays of a step a float16 format would halve (with `final_states`, per episode)."""


def _rounded(windows):
    def draw(self, k, batch, rng):
        out = windows(self, k, batch, rng)
        for name in HALVED:
            out[name] = out[name].astype(np.float16).astype(np.float32)
        return out
    return draw


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--config", default="experiments/quick.yaml")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = p.parse_args()
    cfg = load_experiment(args.config)
    stored = Dataset.windows
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            t = replace(cfg.train, iterations=1, steps_per_iteration=args.steps, seed=seed)
            loss = {}
            for fmt, windows in (("float32", stored), ("float16", _rounded(stored))):
                Dataset.windows = windows
                out = Path(tmp) / f"{fmt}-{seed}"
                train(cfg.model, t, args.dataset, out, {"model": asdict(cfg.model), "train": asdict(t)}, progress=False)
                loss[fmt] = float(np.mean([float(r["loss"]) for r in csv.DictReader(open(out / "loss.csv"))][-100:]))
                shutil.rmtree(out)
            Dataset.windows = stored
            print(f"seed {seed}: mean loss of the last 100 of {args.steps} steps: float32 {loss['float32']:.7f}, "
                  f"float16 {loss['float16']:.7f}, ratio {loss['float16'] / loss['float32']:.6f}")
    data = Dataset(args.dataset)
    for name in HALVED:
        x = np.concatenate([np.asarray(s[name]) for s in data.shards])
        err = np.abs(x.astype(np.float16).astype(np.float32) - x)
        print(f"{name}: largest |value| {np.abs(x).max():.2f}, rounding error largest {err.max():.4f}, mean {err.mean():.5f}")
    files = [f for f in args.dataset.glob("shard-*/*.npy")]
    total = sum(f.stat().st_size for f in files)
    halved = sum(f.stat().st_size for f in files if f.stem in (*HALVED, "final_states")) / 2
    print(f"bytes per episode: {total / data.n_episodes:,.0f} now, {(total - halved) / data.n_episodes:,.0f} with "
          f"float16 ({(total - halved) / total:.2f} x)")


if __name__ == "__main__":
    main()
