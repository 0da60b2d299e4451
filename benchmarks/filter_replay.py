"""The safety filter's own time, without SUMO: record its calls once, replay them through two code trees.

Usage: python benchmarks/filter_replay.py record --controller dt+filter [--model RUN] [--scenarios 100]
           [--speed-noise U] --file calls.pkl
       python benchmarks/filter_replay.py replay --file calls.pkl [--against OTHER_TREE] [--rounds 3]

`record` runs a filtered controller and keeps, per episode, its context and every call of
`Supervisor.correct`: the observation, the inner controller's proposal and the accelerations
commanded. `replay` feeds the same calls to a fresh supervisor of this tree's code (and of
`--against`, a checkout of other code, the two alternated round by round in child processes) and
prints the time per call, their ratio, and how many calls commanded other accelerations than those
recorded: 0 means the code under test decides exactly as the recorded code did. Only the filter runs,
so the time is steady where a whole episode's is not; but a replay is not closed-loop, so a change
that alters any decision is judged by the mismatches, not by its time.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def record(args: argparse.Namespace) -> None:
    from aim import safety
    from experiments.simulate import SimulateJob, run_chunk
    from sumo_bridge.env import EnvConfig

    episodes = []
    reset, correct = safety.Supervisor.reset, safety.Supervisor.correct

    def recording_reset(sup, ctx):
        sup.recorded = (ctx, [])
        episodes.append(sup.recorded)
        return reset(sup, ctx)

    def recording_correct(sup, obs, proposed):
        out = correct(sup, obs, proposed)
        sup.recorded[1].append((obs, proposed.copy(), out.copy()))
        return out

    safety.Supervisor.reset, safety.Supervisor.correct = recording_reset, recording_correct
    env = dataclasses.replace(EnvConfig(), speed_noise=args.speed_noise)
    job = SimulateJob(controller=args.controller, scenarios=args.scenarios, model_path=args.model, batch=50, env=env)
    run_chunk(job, list(range(args.scenarios)))
    tmp = Path(f"{args.file}.tmp")
    with open(tmp, "wb") as f:
        pickle.dump(episodes, f)
    os.replace(tmp, args.file)
    print(f"recorded {sum(len(calls) for _, calls in episodes)} calls of {len(episodes)} episodes to {args.file}")


def replay_once(path: str) -> tuple[float, int, int]:
    """Seconds spent in `correct`, calls, and calls whose accelerations differ from the recorded ones."""
    from aim import safety

    with open(path, "rb") as f:
        episodes = pickle.load(f)
    gc.collect()
    gc.freeze()  # the recorded observations are many long-lived objects, as in a worker's settled heap
    seconds, calls, differ = 0.0, 0, 0
    for ctx, recorded in episodes:
        sup = safety.Supervisor()
        sup.reset(ctx)
        for obs, proposed, out in recorded:
            start = time.perf_counter()
            got = sup.correct(obs, proposed)
            seconds += time.perf_counter() - start
            calls += 1
            differ += not np.array_equal(got, out)
    return seconds, calls, differ


def replay(args: argparse.Namespace) -> None:
    trees = {"this tree": str(Path(__file__).resolve().parents[1])}
    if args.against:
        trees["--against"] = str(Path(args.against).resolve())
    totals = {name: [0.0, 0, 0] for name in trees}
    for r in range(args.rounds):
        for name, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": tree}
            out = subprocess.run([sys.executable, __file__, "_one", "--file", args.file], env=env, cwd=tree,
                                 capture_output=True, text=True)
            if out.returncode != 0:
                sys.exit(f"filter_replay: replay in {tree} failed: {out.stderr.strip().splitlines()[-1]}")
            seconds, calls, differ = out.stdout.split()
            seconds, calls, differ = float(seconds), int(calls), int(differ)
            print(f"round {r + 1}: {name}: {1e6 * seconds / calls:.1f} us per call, {differ} calls differ",
                  flush=True)
            totals[name][0] += seconds
            totals[name][1] += calls
            totals[name][2] = differ
    for name, (seconds, calls, differ) in totals.items():
        print(f"{name}: {1e6 * seconds / calls:.1f} us per call; {differ} of {calls // args.rounds} calls "
              f"command other accelerations than recorded")
    if args.against:
        mine, theirs = (totals[n][0] / totals[n][1] for n in trees)
        print(f"this tree / --against: {mine / theirs:.2f} x the time per call")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["record", "replay", "_one"])
    p.add_argument("--file", required=True, help="the recorded calls (a pickle this script wrote)")
    p.add_argument("--controller", default="dt+filter")
    p.add_argument("--model", default=None)
    p.add_argument("--scenarios", type=int, default=100)
    p.add_argument("--speed-noise", type=float, default=0.0)
    p.add_argument("--against", default=None, help="another source tree to replay, alternated with this one")
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    if args.mode == "record":
        if not args.controller.endswith("+filter"):
            p.error(f"--controller must be a filtered one (NAME+filter), got '{args.controller}'")
        record(args)
        return
    if not Path(args.file).is_file():
        p.error(f"no recorded calls at {args.file}")
    if args.mode == "_one":
        print(*replay_once(args.file))
    else:
        replay(args)


if __name__ == "__main__":
    main()
