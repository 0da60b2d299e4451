"""Instructions per episode of the controlled loop and of SUMO alone, counted by valgrind's callgrind.

Usage: python benchmarks/instructions_per_episode.py [--episodes 200] [--tree OTHER_TREE]

A count is the same for the same run whatever else the machine does, so a change of a few per cent
shows here where `episodes_per_second.py`'s timings (the same two sides) swing by more between
minutes. Each side runs in a child process under `valgrind --tool=callgrind`; a run of no episodes
gives the start-up to subtract. `--tree` counts another checkout's code the same way, beside this one.
Per-episode counts depend on the scenarios (a short run's differ from a long one's), so compare runs of
the same `--episodes`. Needs valgrind (`apt-get install valgrind`); about 5 minutes per tree for 200.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path


def _child(mode: str, episodes: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from episodes_per_second import controlled, free

    from sumo_bridge.env import EnvConfig, IntersectionEnv
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario

    env = IntersectionEnv(EnvConfig(end_on_collision=False))
    scenarios = [make_scenario("four_way", ScenarioConfig(), "test", 0, i) for i in range(max(episodes, 5))]
    controlled(env, scenarios[:5]), free(env, scenarios[:5])  # warm-up: imports, the net's first steps
    if episodes:
        (controlled if mode == "controlled" else free)(env, scenarios[:episodes])


def _count(tree: str, mode: str, episodes: int) -> int:
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, __file__,
           "_child", mode, str(episodes)]
    out = subprocess.run(cmd, cwd=tree, env={**os.environ, "PYTHONPATH": tree}, capture_output=True, text=True)
    found = re.search(r"Collected : (\d+)", out.stderr)
    if out.returncode != 0 or not found:
        sys.exit(f"instructions_per_episode: the run in {tree} failed: {out.stderr.strip().splitlines()[-1:]}")
    return int(found.group(1))


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "_child":
        _child(sys.argv[2], int(sys.argv[3]))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--tree", default=None, help="another source tree, counted the same way")
    args = p.parse_args()
    if shutil.which("valgrind") is None:
        sys.exit("instructions_per_episode: valgrind is not installed (apt-get install valgrind)")
    trees = {"this tree": str(Path(__file__).resolve().parents[1])}
    if args.tree:
        trees["--tree"] = str(Path(args.tree).resolve())
    for name, tree in trees.items():
        start = _count(tree, "controlled", 0)
        ctrl, alone = ((_count(tree, mode, args.episodes) - start) / args.episodes for mode in ("controlled", "free"))
        print(f"{name}: controlled (uncoordinated) {ctrl / 1e6:.2f} M instructions per episode, SUMO alone "
              f"{alone / 1e6:.2f} M; ratio {alone / ctrl:.3f} (as episodes/s would be at equal speed per "
              f"instruction)", flush=True)


if __name__ == "__main__":
    main()
