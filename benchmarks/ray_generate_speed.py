"""Dataset generation on Ray actors against the local process pool, alternated in one run.

Usage: python benchmarks/ray_generate_speed.py [--config experiments/paper.yaml] [--episodes N] [--rounds R]

Both pools are started once (as a command does) and then make the same episodes of the config into
fresh folders, round after round; a round's dataset is the same bytes on both sides (checked). Prints
episodes/s per side, their ratio, episodes/s per worker and bytes per episode, from which the
README's cluster projection is made. Needs the `ray` extra; Ray starts a local instance unless
RAY_ADDRESS names a cluster.
"""
from __future__ import annotations

import argparse
import hashlib
import shutil
import tempfile
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

from experiments.config import load_experiment
from experiments.generate import generate
from experiments.simulate import worker_pool


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode() + p.read_bytes())
    return h.hexdigest()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default="experiments/paper.yaml")
    p.add_argument("--episodes", type=int, default=2000, help="episodes per side per round")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--shard-episodes", type=int, default=100,
                   help="episodes per shard (the unit of work): small enough that both workers stay busy")
    args = p.parse_args()
    cfg = load_experiment(args.config)
    cfg = replace(cfg, dataset=replace(cfg.dataset, shard_episodes=args.shard_episodes))
    totals = {"local": [0.0, 0], "ray": [0.0, 0]}
    size = 0
    with ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        pools = {name: stack.enter_context(worker_pool(args.workers, name)) for name in totals}
        generate(cfg, Path(tmp) / "warm-ray", 20, progress=False, pool=pools["ray"])  # actors' imports, SUMO
        generate(cfg, Path(tmp) / "warm-local", 20, progress=False, pool=pools["local"])
        for r in range(args.rounds):
            digests = {}
            for name, pool in pools.items():
                out = Path(tmp) / f"{name}-{r}"
                start = time.perf_counter()
                generate(cfg, out, args.episodes, progress=False, pool=pool)
                totals[name][0] += time.perf_counter() - start
                totals[name][1] += args.episodes
                digests[name] = _digest(out)
                size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
                shutil.rmtree(out)
            assert digests["local"] == digests["ray"], f"round {r}: the two datasets differ"
    rate = {name: n / t for name, (t, n) in totals.items()}
    print(f"{args.config}: {args.episodes} episodes x {args.rounds} rounds per side, shards of "
          f"{args.shard_episodes}, {args.workers} workers, the same bytes on both sides")
    for name in totals:
        print(f"{name:5s}: {rate[name]:7.1f} episodes/s  ({rate[name] / args.workers:6.1f} per worker)")
    print(f"ray / local: {rate['ray'] / rate['local']:.2f}   bytes per episode: {size / args.episodes:,.0f}")


if __name__ == "__main__":
    main()
