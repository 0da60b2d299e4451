"""Collision and stuck counts of a controller on many scenarios of both networks, for several vehicle counts.

Usage: python benchmarks/safety_validation.py --controller aim [--runs 5:2000,3:500,8:500] [--workers 2]

Prints one line per (network, vehicles): collisions by either check (SUMO's, geometric), stuck
episodes, the largest executed |acceleration|, mean length and mean delay.
"""
from __future__ import annotations

import argparse
import time

from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.scenarios import ScenarioConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--controller", default="aim")
    p.add_argument("--runs", default="5:2000,3:500,8:500", help="vehicles:scenarios pairs")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    runs = [tuple(int(x) for x in pair.split(":")) for pair in args.runs.split(",")]
    for network in ("four_way", "three_way"):
        for n, m in runs:
            start = time.perf_counter()
            job = SimulateJob(controller=args.controller, scenarios=m, env=EnvConfig(network=network),
                              scenario=ScenarioConfig(n_vehicles=n))
            ep, _ = simulate(job, workers=args.workers, progress=False)
            print(f"{args.controller} {network} vehicles={n} scenarios={m}: collisions={int(ep.collision.sum())} "
                  f"(sumo {int(ep.collision_sumo.sum())}, geometric {int(ep.collision_geometric.sum())}) "
                  f"stuck={int(ep.stuck.sum())} max|a|={ep.max_abs_accel_mps2.max():.4f} "
                  f"mean length={ep.length_s.mean():.2f}s mean delay={ep.mean_delay_s.mean():.2f}s "
                  f"[{time.perf_counter() - start:.0f}s]", flush=True)


if __name__ == "__main__":
    main()
