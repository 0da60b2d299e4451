"""Episodes/s of a controller alone and behind the safety filter, both sides alternated in one run.

Usage: python benchmarks/filter_speed.py --controller dt --model RUN [--scenarios 100] [--rounds 3]
           [--play-through] [--speed-noise U]
       python benchmarks/filter_speed.py --controller aim

One process, one core. Prints each side's episodes/s and steps/s per round, the ratios (filtered over
plain), and the filter's own time per call of `Supervisor.correct` (one episode-step: every vehicle of
one episode). By default a collision ends an episode, as in the tables, so where the plain controller
collides its episodes are shorter than the filtered ones: less work, more episodes/s. `--play-through`
gives both sides the same work instead: no collision ends an episode (the vehicles drive on through
each other, as SUMO's collision action "warn" lets them), and every episode runs until its vehicles
have left or the episode limit.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

from aim import safety
from experiments.simulate import SimulateJob, run_chunk
from sumo_bridge.env import EnvConfig


class Timed:
    """Wraps Supervisor.correct to add up its time and calls."""

    def __init__(self) -> None:
        self.seconds, self.calls = 0.0, 0
        self._real = safety.Supervisor.correct
        timed = self

        def correct(sup, obs, proposed):
            start = time.perf_counter()
            out = timed._real(sup, obs, proposed)
            timed.seconds += time.perf_counter() - start
            timed.calls += 1
            return out

        safety.Supervisor.correct = correct


def one(controller: str, args: argparse.Namespace) -> tuple[float, float]:
    env = dataclasses.replace(EnvConfig(), end_on_collision=not args.play_through, speed_noise=args.speed_noise)
    job = SimulateJob(controller=controller, scenarios=args.scenarios, model_path=args.model, batch=args.batch, env=env)
    indices = list(range(args.scenarios))
    start = time.perf_counter()
    rows = run_chunk(job, indices)
    seconds = time.perf_counter() - start
    steps = sum(row["steps"] for row, _ in rows)
    return args.scenarios / seconds, steps / seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--controller", default="dt")
    p.add_argument("--model", default=None)
    p.add_argument("--scenarios", type=int, default=100)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--play-through", action="store_true",
                   help="no collision ends an episode: the same work on both sides")
    p.add_argument("--speed-noise", type=float, default=0.0, help="velocity noise, as Table III's (default 0)")
    args = p.parse_args()
    filtered = args.controller + safety.FILTER_SUFFIX
    one(args.controller, args), one(filtered, args)  # warm up: imports, SUMO, the nets' tile coverage
    timer = Timed()
    plain, behind = [], []
    for r in range(args.rounds):
        plain.append(one(args.controller, args))
        behind.append(one(filtered, args))
        print(f"round {r + 1}: {args.controller} {plain[-1][0]:.1f} episodes/s ({plain[-1][1]:.0f} steps/s), "
              f"{filtered} {behind[-1][0]:.1f} episodes/s ({behind[-1][1]:.0f} steps/s)", flush=True)
    per_episode = [sum(x[1] / x[0] for x in side) / len(side) for side in (plain, behind)]
    ep = sum(b[0] for b in behind) / sum(a[0] for a in plain)
    st = sum(b[1] for b in behind) / sum(a[1] for a in plain)
    print(f"steps per episode: {args.controller} {per_episode[0]:.1f}, {filtered} {per_episode[1]:.1f}")
    print(f"{filtered} / {args.controller}: {ep:.2f}x episodes/s, {st:.2f}x steps/s; the filter's time "
          f"{1e6 * timer.seconds / max(timer.calls, 1):.0f} us per episode-step ({timer.calls} calls)")


if __name__ == "__main__":
    main()
