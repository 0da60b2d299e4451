"""Controlled episodes/s against SUMO stepping the same scenarios with no Python control, in one run.

Usage: python benchmarks/episodes_per_second.py [--episodes N]

Both sides run the same 5-vehicle 4-way scenarios in this process's SUMO, one core. The controlled side
is the full `run_episode` loop with `uncoordinated` (per-step observation, both collision checks,
reward, speed commands), played to the end (episodes do not stop at a collision, so both sides drive
every vehicle out). The free side adds the same vehicles and lets SUMO drive them to the end.
"""
from __future__ import annotations

import argparse
import time

from experiments.process import settle_heap
from sumo_bridge.controllers import Uncoordinated
from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.episode import run_episode
from sumo_bridge.scenarios import ScenarioConfig, make_scenario


def controlled(env: IntersectionEnv, scenarios: list) -> tuple[float, int]:
    ctrl, steps = Uncoordinated(), 0
    start = time.perf_counter()
    for s in scenarios:
        steps += run_episode(env, ctrl, s).metrics["steps"]
    return time.perf_counter() - start, steps


def free(env: IntersectionEnv, scenarios: list) -> tuple[float, int]:
    steps = 0
    start = time.perf_counter()
    for s in scenarios:
        env.session.clear()
        env.schedule(s)  # the same vehicles, inserted the same way; then SUMO alone, nothing per step
        steps += env.session.run_free()
    return time.perf_counter() - start, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=10, help="the two sides alternate in this many rounds")
    args = p.parse_args()
    env = IntersectionEnv(EnvConfig(end_on_collision=False))
    scenarios = [make_scenario("four_way", ScenarioConfig(), "test", 0, i) for i in range(args.episodes)]
    controlled(env, scenarios[:50])  # warm-up
    settle_heap()  # as every simulate and generate worker does after its set-up
    # Alternating rounds: a change in machine load during the run hits both sides alike.
    totals = {"controlled": [0.0, 0], "free": [0.0, 0]}
    size = max(1, len(scenarios) // args.rounds)
    for k in range(0, len(scenarios), size):
        part = scenarios[k:k + size]
        for name, fn in (("controlled", controlled), ("free", free)):
            t, n = fn(env, part)
            totals[name][0] += t
            totals[name][1] += n
    (t_ctrl, n_ctrl), (t_free, n_free) = totals["controlled"], totals["free"]
    eps_ctrl, eps_free = len(scenarios) / t_ctrl, len(scenarios) / t_free
    print(f"episodes: {len(scenarios)} (5 vehicles, four_way), {args.rounds} alternating rounds, one core")
    print(f"controlled (uncoordinated): {eps_ctrl:8.1f} episodes/s  {n_ctrl / t_ctrl:9.0f} steps/s")
    print(f"SUMO alone (no control):    {eps_free:8.1f} episodes/s  {n_free / t_free:9.0f} steps/s")
    print(f"ratio episodes/s: {eps_ctrl / eps_free:.2f}   ratio steps/s: {(n_ctrl / t_ctrl) / (n_free / t_free):.2f}")


if __name__ == "__main__":
    main()
