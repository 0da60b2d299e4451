"""Does float16 storage (dataset format 5) lose anything the model sees? A float32 dataset (format 4) is
rewritten as format 5 by the suite's shard writer, and the experiment's model is trained on
each, the same seeds, one after the other.

Usage: python benchmarks/float16_states.py --dataset DIR [--config experiments/quick.yaml]
                                           [--steps N] [--seeds 0 1 2]

Prints per seed the mean loss of the last 100 steps on both and their ratio, the rounding's largest
and mean error per array, and the bytes per episode of the two folders as they lie on disk. `--steps`
trains one iteration of N steps instead of the config's whole schedule.
"""
from __future__ import annotations

import argparse
import csv
import shutil
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from dt.dataset import ARRAYS, FORMAT_VERSION, HALF_ARRAYS, Dataset, ShardData, write_json_atomic, write_shard
from dt.train import train
from experiments.config import load_experiment


def as_format_5(data: Dataset, out: Path) -> Dataset:
    """The dataset's shards written again by this code's writer, under a manifest of this format."""
    entries = []
    for entry, shard in zip(data.manifest["shards"], data.shards):
        digest = write_shard(ShardData(*(np.asarray(shard[name]) for name in ARRAYS)), out / entry["name"])
        entries.append({**entry, "checksum": digest})
    manifest = {**data.manifest, "format_version": FORMAT_VERSION, "shards": entries}
    write_json_atomic(manifest, out / "manifest.json")
    return Dataset(out)


def last_losses(path: Path) -> float:
    with open(path / "loss.csv") as f:
        return float(np.mean([float(r["loss"]) for r in csv.DictReader(f)][-100:]))


def size_per_episode(data: Dataset) -> float:
    return sum(f.stat().st_size for f in data.path.glob("shard-*/*.npy")) / data.n_episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--config", default="experiments/quick.yaml")
    p.add_argument("--steps", type=int, default=0, help="one iteration of this many steps (0: the config's)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = p.parse_args()
    cfg = load_experiment(args.config)
    data = Dataset(args.dataset)
    if data.version != 4:
        p.error(f"{args.dataset} is format {data.version}; this compares a format-4 dataset (float32) with "
                f"format 5")
    t = replace(cfg.train, iterations=1, steps_per_iteration=args.steps) if args.steps else cfg.train
    with tempfile.TemporaryDirectory() as tmp:
        half = as_format_5(data, Path(tmp) / "format5")
        for seed in args.seeds:
            ts, loss = replace(t, seed=seed), {}
            for name, dataset in (("float32", data), ("float16", half)):
                out = Path(tmp) / f"{name}-{seed}"
                train(cfg.model, ts, dataset.path, out, {"model": asdict(cfg.model), "train": asdict(ts)},
                      progress=False)
                loss[name] = last_losses(out)
                shutil.rmtree(out)
            steps = ts.iterations * ts.steps_per_iteration
            print(f"seed {seed}: mean loss of the last 100 of {steps} steps: "
                  f"float32 {loss['float32']:.7f}, float16 {loss['float16']:.7f}, "
                  f"ratio {loss['float16'] / loss['float32']:.6f}", flush=True)
        for name in HALF_ARRAYS:
            x, y = (np.concatenate([np.asarray(s[name], dtype=np.float32) for s in d.shards])
                    for d in (data, half))
            err = np.abs(y - x)
            print(f"{name}: largest |value| {np.abs(x).max():.2f}, rounding error largest {err.max():.4f}, "
                  f"mean {err.mean():.5f}")
        before, after = size_per_episode(data), size_per_episode(half)
        print(f"bytes per episode on disk: {before:,.0f} float32, {after:,.0f} format 5 "
              f"({after / before:.2f} x)")


if __name__ == "__main__":
    main()
