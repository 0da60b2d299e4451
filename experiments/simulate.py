"""Batch simulation: many scenarios of one controller, over worker processes, to tables.

Each worker process owns one SUMO session (libsumo allows one per process) and reuses it for all the
scenarios it is given. Scenario i depends only on (stream, seed, i), and results are put back in
scenario order, so the tables do not depend on the number of workers.
"""
from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from aim.manager import AimConfig
from aim.safety import FilterConfig
from experiments.process import BACKENDS, WorkerPool, in_order, process_pool, settle_heap
from experiments.registry import make_batch_policy, make_controller, traits
from sumo_bridge.batch import TiledEnvs, run_batched
from sumo_bridge.env import EnvConfig, IntersectionEnv, check_scenario
from sumo_bridge.episode import EpisodeRecord, run_episode
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig, make_scenario
from sumo_bridge.types import DRIVING, Controller

MAX_SCENARIOS = 10_000_000
"""Scenarios one simulation may ask for: more is refused before any runs."""
EPISODE_COLUMNS = ("scenario", "network", "controller", "vehicles", "humans", "seed", "stream", "length_s",
                   "return", "collision", "collision_sumo", "collision_geometric", "collisions",
                   "collision_with_human", "mean_delay_s", "mean_delay_automated_s", "mean_delay_human_s",
                   "stopped_share", "stuck", "vehicles_entered", "vehicles_left", "steps", "max_abs_accel_mps2",
                   "interventions", "mean_correction_mps2", "filter_infeasible")
TRAJECTORY_COLUMNS = ("scenario", "time_s", "vehicle", "route", "x_m", "y_m", "speed_mps", "angle_deg",
                      "route_pos_m", "length_m", "width_m", "accel_mps2")


@dataclass(frozen=True)
class SimulateJob:
    """One batch: `scenarios` scenarios of `controller` on `env.network`."""

    controller: str
    scenarios: int = 100
    seed: int = 0
    stream: str = "test"
    env: EnvConfig = field(default_factory=EnvConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    trajectories: bool = False
    net_path: str | None = None
    """A user's net to run on instead of the built one."""
    model_path: str | None = None
    """Trained model for the 'dt' controller."""
    batch: int = 100
    """Episodes the 'dt' controller plays at once, one forward pass for all (a tiled net in one SUMO)."""
    target_return: float | None = None
    """Initial return-to-go of the 'dt' controller (default: the mean return of its training episodes)."""
    ensemble_age_weight: float | None = None
    """The 'dt' controller's weighting of its action chunks' predictions (default: the model's)."""
    filter: FilterConfig = field(default_factory=FilterConfig)
    """The safety filter of a 'NAME+filter' controller."""
    aim: AimConfig = field(default_factory=AimConfig)
    """The AIM manager's settings (the experiment's `aim:` section), for controllers built from it."""
    torch_threads: int = 1
    """CPU threads for the 'dt' controller's forward passes in each process. One: the default of one
    worker per core then leaves none idle and none oversubscribed (docs/performance.md), and a
    fixed count keeps results independent of the number of workers (the sums' order depends on it)."""

    def __post_init__(self) -> None:
        controller = make_controller(self.controller, self.model_path)
        limit = getattr(controller, "max_vehicles", None)
        if limit is not None and self.scenario.n_vehicles > limit:
            has = f" (the model at {self.model_path} has {limit} vehicle slots)" if self.model_path else ""
            raise ConfigError(f"controller '{self.controller}' drives at most {limit} vehicles{has}, "
                              f"got {self.scenario.n_vehicles}")
        if self.scenario.human_share > 0 and not traits(self.controller).human_drivers:
            raise ConfigError(f"controller '{self.controller}' cannot run with human drivers (--human-share): it "
                              f"plans for commanded vehicles alone")
        if not 1 <= self.scenarios <= MAX_SCENARIOS:
            raise ConfigError(f"scenarios must be at least 1 and at most {MAX_SCENARIOS:,}, got {self.scenarios:,}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.ensemble_age_weight is not None and not math.isfinite(self.ensemble_age_weight):
            raise ConfigError(f"ensemble_age_weight must be a number, got {self.ensemble_age_weight}")
        if self.batch < 1 or self.torch_threads < 1:
            raise ConfigError(f"batch and torch_threads must be >= 1, got {self.batch}, {self.torch_threads}")
        check_scenario(self.env, self.scenario)


_ENVS: dict[tuple, IntersectionEnv | TiledEnvs] = {}
"""This process's environment (a single one, or the tiled ones of batched rollouts); libsumo holds one
simulation per process, so making another replaces it."""


def _env_for(job: SimulateJob, junction_type: str) -> IntersectionEnv:
    key = ("single", job.env, junction_type, job.net_path)
    if key not in _ENVS or not _ENVS[key].session.is_current:
        _ENVS.clear()
        _ENVS[key] = IntersectionEnv(job.env, junction_type, None if job.net_path is None else Path(job.net_path))
        settle_heap()
    return _ENVS[key]


def _tiled_for(job: SimulateJob) -> TiledEnvs:
    """The batch's copies of the net; a single one with human-driven vehicles, whose episodes each need a
    simulation of their own (`IntersectionEnv.begin`)."""
    copies = 1 if job.scenario.human_share > 0 else job.batch
    key = ("tiled", job.env, copies)
    if key not in _ENVS or not _ENVS[key].session.is_current:
        _ENVS.clear()
        _ENVS[key] = TiledEnvs(job.env, copies)
        settle_heap()
    return _ENVS[key]


def trajectory_rows(record: EpisodeRecord, length_m: float, width_m: float) -> list[tuple]:
    """One row per driving vehicle per step; `accel_mps2` is what the following step applied."""
    routes = [f"{v.origin}_to_{v.destination}" for v in record.scenario.vehicles]
    rows = []
    last = len(record.observations) - 1
    for t, obs in enumerate(record.observations):
        for i in np.flatnonzero(obs.status == DRIVING):
            accel = float(record.actions_mps2[t, i]) if t < last else float("nan")
            rows.append((record.scenario.index, obs.time_s, int(i), routes[i], obs.state[i, 0], obs.state[i, 1],
                         obs.state[i, 2], obs.angle_deg[i], obs.route_pos_m[i], length_m, width_m, accel))
    return rows


_CONTROLLERS: dict[str, Controller] = {}
"""This process's controllers: AIM and the optimal schedule precompute route geometry once, and every
controller starts each episode afresh in `reset`."""


def run_chunk(job: SimulateJob, indices: list[int]) -> list[tuple[dict, list[tuple]]]:
    """Run scenarios `indices` of the job in this process: an episode row and its trajectory rows each."""
    scenarios = [make_scenario(job.env.network, job.scenario, job.stream, job.seed, i) for i in indices]
    if traits(job.controller).batched:
        import torch

        torch.set_num_threads(job.torch_threads)
        policy = make_batch_policy(job.controller, job.model_path, job.target_return, job.ensemble_age_weight,
                                   job.filter)
        records = run_batched(_tiled_for(job), policy, scenarios)
        return [_rows(job, index, record) for index, record in zip(indices, records)]
    key = f"{job.controller}:{job.model_path}:{job.filter}:{job.aim}"
    if key not in _CONTROLLERS:
        _CONTROLLERS[key] = make_controller(job.controller, job.model_path, job.filter, {"aim": job.aim})
    controller = _CONTROLLERS[key]
    env = _env_for(job, controller.junction_type)
    # each record's rows as soon as it ends: its observations are freed then, not kept for the chunk
    return [_rows(job, index, run_episode(env, controller, s)) for index, s in zip(indices, scenarios)]


def _rows(job: SimulateJob, index: int, record: EpisodeRecord) -> tuple[dict, list[tuple]]:
    row = {"scenario": index, "network": job.env.network, "controller": job.controller,
           "vehicles": job.scenario.n_vehicles, "seed": job.seed, "stream": job.stream, **record.metrics}
    traj = trajectory_rows(record, job.env.vehicle.length_m, job.env.vehicle.width_m) if job.trajectories else []
    return row, traj


def _chunks(job: SimulateJob, workers: int) -> tuple[int, Iterator[list[int]]]:
    """How many tasks, and the scenario indices of each, made as they are needed. A 'dt' task is one
    batch: fixed by `batch`, not by the workers, so the episodes played together (and so the results)
    do not depend on the number of workers."""
    n = job.scenarios
    size = job.batch if traits(job.controller).batched else max(1, min(25, n // (workers * 4) or 1))
    return -(-n // size), (list(range(k, min(k + size, n))) for k in range(0, n, size))


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


@contextmanager
def worker_pool(workers: int | None, backend: str = "local") -> Iterator[WorkerPool | None]:
    """Worker processes for several `simulate` calls: `workers` local ones (None for one worker: the
    calls run here), or Ray actors (`workers`, default one per CPU of the cluster). Each keeps its
    imports, SUMO session and controllers from one call to the next, so a series of short calls
    (selection's candidates, an experiment's evaluations) starts them once instead of per call."""
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend '{backend}' (known: {', '.join(BACKENDS)})")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if backend == "ray":
        from experiments.ray_pool import RayPool

        with RayPool(workers) as pool:
            yield pool
        return
    workers = workers or default_workers()
    if workers == 1:
        yield None
        return
    with process_pool(workers) as pool:
        yield pool


def given_or_own(pool: WorkerPool | None, workers: int):
    """`pool` itself if given (not closed here), else a local `worker_pool(workers)` for the block."""
    return nullcontext(pool) if pool is not None else worker_pool(workers)


def stream(job: SimulateJob, workers: int = 1, progress: bool = True,
           pool: WorkerPool | None = None) -> Iterator[list[tuple[dict, list[tuple]]]]:
    """Each task's (episode row, trajectory rows) in scenario order, as they are done. At most a few
    tasks per worker are queued at a time, so memory does not grow with the number of scenarios. With
    `pool` (from `worker_pool`) they run in its workers instead of ones started here."""
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    workers = pool.workers if pool is not None else workers
    n_tasks, chunks = _chunks(job, workers)
    # disable=None: a bar on a terminal only; written to a log it would be thousands of redraws
    bar = tqdm(total=job.scenarios, unit="ep", desc=f"{job.controller} {job.env.network}",
               disable=None if progress else True, leave=False)
    try:
        if pool is not None:
            yield from _in_order(pool, job, chunks, bar, 2 * workers)
        elif workers == 1:
            for chunk in chunks:
                part = run_chunk(job, chunk)
                bar.update(len(part))
                yield part
        else:
            with process_pool(min(workers, n_tasks)) as own:
                yield from _in_order(own, job, chunks, bar, 2 * workers)
    finally:
        bar.close()


def simulate(job: SimulateJob, workers: int = 1, progress: bool = True,
             pool: WorkerPool | None = None) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """Episodes table (one row per scenario) and, if asked, the trajectories table."""
    results = [r for part in stream(job, workers, progress, pool) for r in part]
    episodes = pd.DataFrame([r for r, _ in results], columns=list(EPISODE_COLUMNS))
    trajectories = None
    if job.trajectories:
        trajectories = pd.DataFrame([row for _, t in results for row in t], columns=list(TRAJECTORY_COLUMNS))
    return episodes, trajectories


def simulate_to(job: SimulateJob, folder: Path, workers: int = 1, progress: bool = True,
                pool: WorkerPool | None = None) -> Path:
    """The job's episodes.csv (and trajectories.csv) in `folder`; returns episodes.csv."""
    episodes = folder / "episodes.csv"
    write_episodes(job, episodes, folder / "trajectories.csv" if job.trajectories else None, workers, progress,
                   pool)
    return episodes


def write_episodes(job: SimulateJob, episodes: Path, trajectories: Path | None = None, workers: int = 1,
                   progress: bool = True, pool: WorkerPool | None = None) -> None:
    """The job's episode rows (and trajectory rows) written as the episodes finish: the same bytes as
    `simulate`'s tables written whole, in memory that does not grow with the scenarios. Each file is
    written under a temporary name and renamed at the end."""
    names = {"episodes": (episodes, EPISODE_COLUMNS)}
    if trajectories is not None:
        names["trajectories"] = (trajectories, TRAJECTORY_COLUMNS)
    tmp = {k: path.with_name(f".{path.name}.tmp") for k, (path, _) in names.items()}
    files = {k: open(t, "w", newline="") for k, t in tmp.items()}
    try:
        first = True
        for part in stream(job, workers, progress, pool):
            rows = {"episodes": [r for r, _ in part], "trajectories": [row for _, t in part for row in t]}
            for k, fh in files.items():
                pd.DataFrame(rows[k], columns=list(names[k][1])).to_csv(fh, header=first, index=False)
            first = False
        for k, fh in files.items():
            fh.close()
            os.replace(tmp[k], names[k][0])
    finally:
        for k, fh in files.items():
            fh.close()
            tmp[k].unlink(missing_ok=True)


def _in_order(pool: WorkerPool, job: SimulateJob, chunks: Iterator[list[int]], bar: tqdm,
              ahead: int) -> Iterator[list[tuple[dict, list[tuple]]]]:
    """The tasks' results in order, with at most `ahead` tasks submitted and not yet taken."""
    for part in in_order(pool, run_chunk, ((job, chunk) for chunk in chunks), ahead):
        bar.update(len(part))
        yield part


def write_csv_atomic(frame: pd.DataFrame, path: Path) -> None:
    """Write to a temporary name beside `path`, then rename: a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        frame.to_csv(tmp, index=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
