"""Selection's rollouts with worker processes shared across candidates against processes started per
candidate, in one run.

Usage: python benchmarks/selection_pool_speed.py --model RUN_DIR [--candidates 8] [--scenarios 100]
                                                 [--workers 2] [--batch 50]

Each side drives the run's kept models (RUN_DIR/iterations/*, the last `--candidates` of them) on the
same validation scenarios, one `simulate` call per model as `experiments.selection` does: the "per
call" side starts its workers (spawn, imports, SUMO) in every call, as selection did before it shared
a pool; the "shared" side opens one `worker_pool` for all calls. The shared side runs first (the
other then finds the files in the page cache), and both must give the same episodes.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

from experiments.config import load_experiment
from experiments.simulate import SimulateJob, simulate, worker_pool


def drive_all(jobs: list[SimulateJob], workers: int, shared: bool) -> tuple[float, list[pd.DataFrame]]:
    start = time.perf_counter()
    if shared:
        with worker_pool(workers) as pool:
            tables = [simulate(job, workers, progress=False, pool=pool)[0] for job in jobs]
    else:
        tables = [simulate(job, workers, progress=False)[0] for job in jobs]
    return time.perf_counter() - start, tables


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", required=True, help="a training run with kept iterations")
    p.add_argument("--config", default="experiments/dt_cpu.yaml")
    p.add_argument("--candidates", type=int, default=8)
    p.add_argument("--scenarios", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=50)
    args = p.parse_args()
    kept = sorted((Path(args.model) / "iterations").glob("*/model.json"))[-args.candidates:]
    if not kept:
        raise SystemExit(f"{args.model} has no kept iterations (iterations/*/model.json)")
    cfg = load_experiment(args.config)
    jobs = [SimulateJob(controller="dt", scenarios=args.scenarios, stream="validation", env=cfg.env,
                        scenario=cfg.scenario, model_path=str(m.parent), batch=args.batch) for m in kept]
    shared_s, shared = drive_all(jobs, args.workers, shared=True)
    per_call_s, per_call = drive_all(jobs, args.workers, shared=False)
    for a, b in zip(shared, per_call):
        pd.testing.assert_frame_equal(a, b)
    n = len(jobs) * args.scenarios
    print(f"{len(jobs)} candidates x {args.scenarios} scenarios, {args.workers} workers, batch {args.batch}")
    print(f"  workers per call: {per_call_s:7.1f} s  {n / per_call_s:5.1f} episodes/s")
    print(f"  one shared pool : {shared_s:7.1f} s  {n / shared_s:5.1f} episodes/s")
    print(f"  shared / per call: {per_call_s / shared_s:.2f}x faster; same episodes on both sides")


if __name__ == "__main__":
    main()
