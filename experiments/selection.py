"""Choosing the model among a run's iterations by driving it: closed-loop validation.

A model's collision rate in SUMO moves a lot from one iteration's weights to the next while its
training loss hardly does, and its rate on validation scenarios follows its rate on test scenarios
(docs/findings.md). With `selection.scenarios: N` every iteration's model
is kept, each drives N scenarios of a stream of their own ('validation': neither the training data's
nor the test scenarios), and the one with the lowest collision rate (ties: the shortest mean episode)
becomes the run's model (`<run>/selected/`). Not in the paper, which uses the last weights;
`selection.scenarios: 0` (the default) is that.

With `selection.finalists: F` the choice has a second round: the best F iterations by the first
round (the same rule) drive `finalist_scenarios` more validation scenarios (seed `seed + 1`, so none
repeats), and the run's model is the finalist with the lowest collision rate over both rounds
together. The best of many candidates on few scenarios is partly the luckiest (the winner's curse);
more scenarios for the few that can win cost little: 6 x 400 scenarios beside 40 x 200.

With `selection.target_return_scales` each iteration's model drives the validation scenarios once
per initial return-to-go, each a multiple of the model's default (the mean return of its training
episodes), and a candidate is an (iteration, scale) pair: the return-to-go a rollout is asked for
moves its collision rate about as much as the iteration does, and no one value is best for every
model (docs/findings.md). The chosen pair's return-to-go is
saved with the run's model, so `--model RUN` rolls out with it. `[1.0]` (the default) is the paper's.

Each result is recorded in `<run>/selection.json` as soon as it is measured, so an interrupted
selection goes on where it stopped, and a run continued with more iterations measures only the new
ones (and the finalists not measured yet). `selection.first_iteration` leaves a run's first
models out of the choice.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import pandas as pd

from dt.dataset import write_json_atomic
from dt.config import copy_model
from experiments.registry import LEARNED
from experiments.process import WorkerPool
from experiments.simulate import SimulateJob, given_or_own, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig

Drive = Callable[[SimulateJob], pd.DataFrame]
"""Runs a job's rollouts, returns its episodes table."""


@dataclass(frozen=True)
class SelectionConfig:
    """Closed-loop validation of every iteration's model after training."""

    scenarios: int = 0
    """Validation scenarios per iteration; 0: no selection, the last iteration's model (the paper's)."""
    seed: int = 0
    """Seed of the validation scenarios (stream 'validation')."""
    batch: int = 50
    """Episodes played at once, one forward pass per step (one SUMO worker per batch)."""
    finalists: int = 0
    """Iterations, the best by the first round, that drive `finalist_scenarios` more; 0: one round."""
    finalist_scenarios: int = 400
    """Validation scenarios (seed `seed + 1`) of each finalist in the second round."""
    target_return_scales: tuple[float, ...] = (1.0,)
    """Initial returns-to-go each model drives with, as multiples of its default (the mean return of
    its training episodes); the chosen one is saved with the run's model."""
    first_iteration: int = 1
    """The earliest iteration whose model is a candidate: the first models of a run are undertrained
    and collide far more often, so driving them only costs time."""

    def __post_init__(self) -> None:
        if self.scenarios < 0 or self.seed < 0:
            raise ConfigError(f"selection.scenarios and selection.seed must be >= 0, got {self.scenarios}, {self.seed}")
        if self.batch < 1:
            raise ConfigError(f"selection.batch must be >= 1, got {self.batch}")
        if self.finalists < 0 or self.finalist_scenarios < 1:
            raise ConfigError(f"selection.finalists must be >= 0 and selection.finalist_scenarios >= 1, got "
                              f"{self.finalists}, {self.finalist_scenarios}")
        if self.first_iteration < 1:
            raise ConfigError(f"selection.first_iteration must be >= 1, got {self.first_iteration}")
        if self.finalists and not self.scenarios:
            raise ConfigError("selection.finalists needs selection.scenarios > 0 (the first round)")
        scales = self.target_return_scales
        if not scales or any(not 0 < x <= 10 for x in scales) or len(set(scales)) != len(scales):
            raise ConfigError(f"selection.target_return_scales must be distinct values in (0, 10], got {list(scales)}")

    def first_round(self) -> dict:
        """The settings the first round's measurements depend on."""
        return {"scenarios": self.scenarios, "seed": self.seed, "batch": self.batch}


def rank(row: dict) -> tuple:
    """Better rows first: the lower collision rate; among equal rates, the shorter mean episode, then
    the earlier iteration, then the scale nearer the default."""
    scale = scale_of(row)
    return row["collision_rate"], row["mean_length_s"], row["iteration"], abs(scale - 1.0), scale


def scale_of(row: dict) -> float:
    """A row's target-return scale (rows recorded without one were driven at the default)."""
    return row.get("target_return_scale", 1.0)


def best_iteration(rows: list[dict]) -> dict:
    """The best row by `rank`."""
    return min(rows, key=rank)


def pooled(row: dict, first_scenarios: int) -> dict:
    """A finalist's row with its rates over both rounds' scenarios together."""
    final, n2 = row["final"], row["final"]["scenarios"]
    n = first_scenarios + n2
    return {"iteration": row["iteration"], "target_return_scale": scale_of(row),
            "collision_rate": (row["collision_rate"] * first_scenarios + final["collision_rate"] * n2) / n,
            "mean_length_s": (row["mean_length_s"] * first_scenarios + final["mean_length_s"] * n2) / n}


def default_target_return(folder: Path) -> float:
    """The initial return-to-go a model folder's rollouts start from unless told otherwise."""
    return float(json.loads((folder / "model.json").read_text())["normaliser"]["target_return"])


def _several(cfg: SelectionConfig) -> bool:
    return cfg.target_return_scales != (1.0,)


def _at(cfg: SelectionConfig, scale: float) -> str:
    """How a progress line names a candidate's return-to-go (nothing when there is one)."""
    return f" at {scale:g} x the default return-to-go" if _several(cfg) else ""


def _drive(folder: Path, scale: float, scenarios: int, seed: int, cfg: SelectionConfig, env: EnvConfig,
           scenario: ScenarioConfig, run: Drive) -> dict:
    target = None if scale == 1.0 else scale * default_target_return(folder)
    job = SimulateJob(controller=LEARNED, scenarios=scenarios, seed=seed, stream="validation", env=env,
                      scenario=scenario, model_path=str(folder), batch=cfg.batch, target_return=target)
    episodes = run(job)
    return {"collision_rate": float(episodes["collision"].mean()), "mean_length_s": float(episodes["length_s"].mean())}


def select_model(out: Path, iterations: int, cfg: SelectionConfig, env: EnvConfig, scenario: ScenarioConfig,
                 workers: int = 1, progress: bool = True, say=lambda text: print(text, flush=True),
                 tell=None, pool: WorkerPool | None = None) -> dict:
    """Measure the iterations of run `out` not yet measured (and the finalists, with `cfg.finalists`),
    put the best one in `out/selected/` and return the selection record (the setting, one row per
    iteration, the one chosen). Each candidate's line goes to `tell` (default: `say`), the finalists'
    and the choice to `say`."""
    setting = json.loads(json.dumps({"selection": cfg.first_round(), "env": asdict(env), "scenario": asdict(scenario)}))
    path = out / "selection.json"
    record = json.loads(path.read_text()) if path.is_file() else {}
    kept = record.get("rows", []) if record.get("setting") == setting else []
    rows = {(r["iteration"], scale_of(r)): r for r in kept}

    def save(**chosen) -> dict:
        record = {"setting": setting, "rows": [rows[k] for k in sorted(rows)], **chosen}
        write_json_atomic(record, path)
        return record

    with given_or_own(pool, workers) as pool:  # the candidates' rollouts share worker processes
        def run(job: SimulateJob) -> pd.DataFrame:
            return simulate(job, workers, progress=progress, pool=pool)[0]

        best = _rounds(out, iterations, rows, save, cfg, env, scenario, run, say, tell or say)
    folder = out / "iterations" / f"{best['iteration']:02d}"
    scale = scale_of(best)
    target = scale * default_target_return(folder)
    copy_model(folder, out / "selected", target_return=None if scale == 1.0 else target)
    record = save(selected=best["iteration"], target_return_scale=scale, target_return=target)
    at = f" with a return-to-go of {target:.1f} ({scale:g} x its default)" if _several(cfg) else ""
    say(f"selection: the model of iteration {best['iteration']}{at} is the run's model ({out / 'selected'})")
    return record


def _rounds(out: Path, iterations: int, rows: dict, save, cfg: SelectionConfig, env: EnvConfig,
            scenario: ScenarioConfig, run: Drive, say, tell) -> dict:
    """Drive every (iteration, scale) pair not in `rows` yet, then the finalists; returns the best row."""
    scales, candidates = cfg.target_return_scales, range(cfg.first_iteration, iterations + 1)
    if not candidates:
        raise ConfigError(f"selection.first_iteration is {cfg.first_iteration} but the run has {iterations} "
                          f"iterations")
    for it in candidates:
        folder = out / "iterations" / f"{it:02d}"
        if all((it, x) in rows for x in scales):
            continue
        if not (folder / "model.json").is_file():
            raise ConfigError(f"{out} has no model kept for iteration {it} (trained without selection); "
                              f"choose another --out or remove it")
        for x in scales:
            if (it, x) in rows:
                continue
            row = {"iteration": it, **({"target_return_scale": x} if x != 1.0 else {}),
                   **_drive(folder, x, cfg.scenarios, cfg.seed, cfg, env, scenario, run)}
            rows[it, x] = row
            tell(f"selection: iteration {it}/{iterations}{_at(cfg, x)}: collision rate "
                 f"{row['collision_rate']:.3f}, mean length {row['mean_length_s']:.2f} s on "
                 f"{cfg.scenarios} validation scenarios")
            save()
    measured = [rows[it, x] for it in candidates for x in scales]
    if cfg.finalists:
        return _final_round(out, measured, save, cfg, env, scenario, run, say)
    return best_iteration(measured)


def _final_round(out: Path, measured: list[dict], save, cfg: SelectionConfig, env: EnvConfig,
                 scenario: ScenarioConfig, run: Drive, say) -> dict:
    """Drive the best `cfg.finalists` of the first round on `cfg.finalist_scenarios` more scenarios;
    returns the finalists' best row over both rounds."""
    finalists = sorted(measured, key=rank)[:cfg.finalists]
    for row in finalists:
        if row.get("final", {}).get("scenarios") == cfg.finalist_scenarios:
            continue
        folder, scale = out / "iterations" / f"{row['iteration']:02d}", scale_of(row)
        row["final"] = {"scenarios": cfg.finalist_scenarios,
                        **_drive(folder, scale, cfg.finalist_scenarios, cfg.seed + 1, cfg, env, scenario, run)}
        both = pooled(row, cfg.scenarios)
        say(f"selection: finalist iteration {row['iteration']}{_at(cfg, scale)}: collision rate "
            f"{row['final']['collision_rate']:.3f} on {cfg.finalist_scenarios} more scenarios, "
            f"{both['collision_rate']:.3f} on all {cfg.scenarios + cfg.finalist_scenarios}")
        save()
    return best_iteration([pooled(r, cfg.scenarios) for r in finalists])
