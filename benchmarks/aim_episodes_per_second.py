"""AIM episodes/s (the default, with offers, and the paper's `aim-fcfs`) against uncoordinated
episodes/s on the same scenarios, in one run, one core.

Usage: python benchmarks/aim_episodes_per_second.py [--episodes N] [--rounds R]

All play the same 5-vehicle 4-way scenarios to the end (the uncoordinated run does not stop at its
collisions), alternating in rounds so a change in machine load hits both alike. AIM's route coverage
is computed before timing starts, as a dataset run computes it once per worker.
"""
from __future__ import annotations

import argparse
import time

from aim.manager import AimController, AimFcfsController
from experiments.process import settle_heap
from sumo_bridge.controllers import Uncoordinated
from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.episode import run_episode
from sumo_bridge.scenarios import ScenarioConfig, make_scenario


def timed(env: IntersectionEnv, controller, scenarios: list) -> tuple[float, int]:
    steps = 0
    start = time.perf_counter()
    for s in scenarios:
        steps += run_episode(env, controller, s).metrics["steps"]
    return time.perf_counter() - start, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=10)
    args = p.parse_args()
    env = IntersectionEnv(EnvConfig(end_on_collision=False))
    scenarios = [make_scenario("four_way", ScenarioConfig(), "train", 0, i, per_combination=True)
                 for i in range(args.episodes)]
    sides = {"aim": AimController(), "aim-fcfs": AimFcfsController(), "uncoordinated": Uncoordinated()}
    for c in sides.values():
        timed(env, c, scenarios[:20])  # warm-up, and AIM's one-off coverage
    settle_heap()  # as every simulate and generate worker does after its set-up
    totals = {name: [0.0, 0] for name in sides}
    size = max(1, len(scenarios) // args.rounds)
    for k in range(0, len(scenarios), size):
        for name, c in sides.items():
            t, n = timed(env, c, scenarios[k:k + size])
            totals[name][0] += t
            totals[name][1] += n
    rate = {name: len(scenarios) / t for name, (t, _) in totals.items()}
    steps = {name: n / t for name, (t, n) in totals.items()}
    print(f"episodes: {len(scenarios)} (5 vehicles, four_way), {args.rounds} alternating rounds, one core")
    for name in sides:
        print(f"{name:14s} {rate[name]:8.1f} episodes/s  {steps[name]:9.0f} steps/s")
    for name in ("aim", "aim-fcfs"):
        print(f"ratio {name} / uncoordinated: episodes/s {rate[name] / rate['uncoordinated']:.2f}   "
              f"steps/s {steps[name] / steps['uncoordinated']:.2f}")


if __name__ == "__main__":
    main()
