"""Collision and stuck counts of a controller on many scenarios of both networks, for several vehicle counts.

Usage: python benchmarks/safety_validation.py --controller aim+filter [--runs 5:1000,3:300,8:300,12:300]
       [--noise 0.02] [--flow 10] [--model RUN] [--check-invariant] [--workers 2]
       [--human-share P --human-sigma S] [--seed K]

Prints one line per (network, vehicles): collisions by either check (SUMO's, geometric), stuck
episodes, the largest executed |acceleration|, mean length and delay and, for a filtered controller,
its interventions and the vehicle-steps it found no safe action for. `--flow N` adds N continuous-flow
runs per network (300 s of arrivals, a collision removes its vehicles and the run goes on).
`--seed` draws other test scenarios than the tables' (seed 0), to check on scenarios no one tuned for.
"""
from __future__ import annotations

import argparse
import time

from aim.safety import FilterConfig
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.scenarios import ScenarioConfig


def report(label: str, ep, seconds: float) -> None:
    extra = ""
    if ep["interventions"].notna().any():
        extra = (f" interventions={ep.interventions.mean():.3f} correction={ep.mean_correction_mps2.mean():.2f}"
                 f" infeasible_steps={int(ep.filter_infeasible.sum())}")
    print(f"{label}: collisions={int(ep.collision.sum())} (with a human {int(ep.collision_with_human.sum())}, "
          f"sumo {int(ep.collision_sumo.sum())}, geometric "
          f"{int(ep.collision_geometric.sum())}, pairs {int(ep.collisions.sum())}) stuck={int(ep.stuck.sum())} "
          f"max|a|={ep.max_abs_accel_mps2.max():.4f} mean length={ep.length_s.mean():.2f}s "
          f"mean delay={ep.mean_delay_s.mean():.2f}s vehicles={int(ep.vehicles_entered.sum())}{extra} "
          f"[{seconds:.0f}s]", flush=True)


def parse_runs(parser: argparse.ArgumentParser, text: str) -> list[tuple[int, int]]:
    """`--runs` as (vehicles, scenarios) pairs; a malformed one is a one-line usage error."""
    try:
        runs = [(int(v), int(n)) for v, n in (pair.split(":") for pair in text.split(",") if pair)]
    except ValueError:
        parser.error(f"--runs must be vehicles:scenarios pairs such as 5:1000,3:300, got '{text}'")
    if not runs or any(v < 1 or n < 1 for v, n in runs):
        parser.error(f"--runs needs at least one pair of positive counts, got '{text}'")
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--controller", default="aim")
    p.add_argument("--runs", default="5:2000,3:500,8:500", help="vehicles:scenarios pairs")
    p.add_argument("--noise", type=float, default=0.0, help="velocity noise u_max")
    p.add_argument("--flow", type=int, default=0, help="continuous-flow runs per network")
    p.add_argument("--model", default=None, help="trained model, for dt and dt+filter")
    p.add_argument("--check-invariant", action="store_true", help="the filter asserts its invariant each step")
    p.add_argument("--networks", default="four_way,three_way")
    p.add_argument("--human-share", type=float, default=0.0, help="share of human-driven vehicles")
    p.add_argument("--human-sigma", type=float, default=0.0, help="their driver imperfection")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0, help="the test scenarios' seed")
    args = p.parse_args()
    runs = parse_runs(p, args.runs)
    fcfg = FilterConfig(check_invariant=args.check_invariant)
    mix = f" humans={args.human_share} sigma={args.human_sigma}" if args.human_share else ""
    for network in args.networks.split(","):
        env = EnvConfig(network=network, speed_noise=args.noise)
        for n, m in runs:
            start = time.perf_counter()
            scen = ScenarioConfig(n_vehicles=n, human_share=args.human_share, human_sigma=args.human_sigma)
            job = SimulateJob(controller=args.controller, scenarios=m, seed=args.seed, env=env, scenario=scen,
                              model_path=args.model, filter=fcfg, batch=50)
            ep, _ = simulate(job, workers=args.workers, progress=False)
            label = f"{args.controller} {network} vehicles={n} noise={args.noise}{mix} seed={args.seed}"
            report(f"{label} scenarios={m}", ep, time.perf_counter() - start)
        if args.flow:
            start = time.perf_counter()
            flow_env = EnvConfig(network=network, speed_noise=args.noise, max_in_area=5, admit_until_s=300.0,
                                 max_episode_s=420.0, end_on_collision=False, remove_collided=True)
            job = SimulateJob(controller=args.controller, scenarios=args.flow, seed=args.seed, env=flow_env,
                              scenario=ScenarioConfig(flow_s=300.0, flow_rate_vps=0.5, human_share=args.human_share,
                                                      human_sigma=args.human_sigma), model_path=args.model,
                              filter=fcfg, batch=args.flow)
            ep, _ = simulate(job, workers=args.workers, progress=False)
            label = f"{args.controller} {network} continuous 300 s noise={args.noise}{mix} seed={args.seed}"
            report(f"{label} runs={args.flow}", ep, time.perf_counter() - start)


if __name__ == "__main__":
    main()
