"""Choosing the model among a run's iterations by driving it: closed-loop validation.

A model's collision rate in SUMO moves a lot from one iteration's weights to the next while its
training loss hardly does (the CPU default's seed-0 run, a model every 250 steps: 0.143 to 0.373 of
the same 300 test scenarios from the 750th step on; the rates on validation scenarios follow the
test rates, correlation 0.93). With `selection.scenarios: N` every iteration's model
is kept, each drives N scenarios of a stream of their own ('validation': neither the training data's
nor the test scenarios), and the one with the lowest collision rate (ties: the shortest mean episode)
becomes the run's model (`<run>/selected/`). Not in the paper, which uses the last weights;
`selection.scenarios: 0` (the default) is that.

Each iteration's result is recorded in `<run>/selection.json` as soon as it is measured, so an
interrupted selection goes on where it stopped, and a run continued with more iterations measures
only the new ones.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from dt.dataset import write_json_atomic
from dt.train import copy_model
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig


@dataclass(frozen=True)
class SelectionConfig:
    """Closed-loop validation of every iteration's model after training."""

    scenarios: int = 0
    """Validation scenarios per iteration; 0: no selection, the last iteration's model (the paper's)."""
    seed: int = 0
    """Seed of the validation scenarios (stream 'validation')."""
    batch: int = 50
    """Episodes played at once, one forward pass per step (one SUMO worker per batch)."""

    def __post_init__(self) -> None:
        if self.scenarios < 0 or self.seed < 0:
            raise ConfigError(f"selection.scenarios and selection.seed must be >= 0, got {self.scenarios}, {self.seed}")
        if self.batch < 1:
            raise ConfigError(f"selection.batch must be >= 1, got {self.batch}")


def best_iteration(rows: list[dict]) -> dict:
    """The row with the lowest collision rate; among equal rates, the shortest mean episode, then the
    earliest iteration."""
    return min(rows, key=lambda r: (r["collision_rate"], r["mean_length_s"], r["iteration"]))


def select_model(out: Path, iterations: int, cfg: SelectionConfig, env: EnvConfig, scenario: ScenarioConfig,
                 workers: int = 1, progress: bool = True, say=lambda text: print(text, flush=True)) -> dict:
    """Measure the iterations of run `out` not yet measured, put the best one in `out/selected/` and
    return the selection record (the setting, one row per iteration, the one chosen)."""
    setting = json.loads(json.dumps({"selection": asdict(cfg), "env": asdict(env), "scenario": asdict(scenario)}))
    path = out / "selection.json"
    record = json.loads(path.read_text()) if path.is_file() else {}
    rows = {r["iteration"]: r for r in record.get("rows", [])} if record.get("setting") == setting else {}
    for it in range(1, iterations + 1):
        folder = out / "iterations" / f"{it:02d}"
        if it in rows:
            continue
        if not (folder / "model.json").is_file():
            raise ConfigError(f"{out} has no model kept for iteration {it} (trained without selection); "
                              f"choose another --out or remove it")
        job = SimulateJob(controller="dt", scenarios=cfg.scenarios, seed=cfg.seed, stream="validation", env=env,
                          scenario=scenario, model_path=str(folder), batch=cfg.batch)
        episodes, _ = simulate(job, workers, progress=progress)
        rows[it] = {"iteration": it, "collision_rate": float(episodes["collision"].mean()),
                    "mean_length_s": float(episodes["length_s"].mean())}
        say(f"selection: iteration {it}/{iterations}: collision rate {rows[it]['collision_rate']:.3f}, "
            f"mean length {rows[it]['mean_length_s']:.2f} s on {cfg.scenarios} validation scenarios")
        write_json_atomic({"setting": setting, "rows": [rows[i] for i in sorted(rows)]}, path)
    measured = [rows[i] for i in range(1, iterations + 1)]
    best = best_iteration(measured)
    copy_model(out / "iterations" / f"{best['iteration']:02d}", out / "selected")
    record = {"setting": setting, "rows": [rows[i] for i in sorted(rows)], "selected": best["iteration"]}
    write_json_atomic(record, path)
    say(f"selection: the model of iteration {best['iteration']} is the run's model ({out / 'selected'})")
    return record
