"""`intersect run`: one experiment file end to end — generate, train, evaluate — into results/<name>/.

Every stage records the hash of the resolved config it was made from in `stages.json`. A stage whose
output exists under the same hash is skipped; a changed config makes the stage (and what depends on
it) again; an interrupted stage resumes (datasets by shard, training by checkpoint) or is redone
(evaluations: each writes its CSV atomically at the end). Each stage also records a fingerprint of
the suite's source it was made with (`code_fingerprint`). An evaluation is keyed by it, so a changed
controller or filter is evaluated again. A dataset or model made by other code is reused, as it costs
most to make, and the run says so.

Layout of results/<name>/:
    config.yaml                the resolved experiment config
    stages.json                stage -> config hash; code:<stage> -> source fingerprint
    dataset/                   the offline dataset (AIM + collision episodes)
    model/                     the Decision Transformer of evaluate.model_share (`--model` accepts it)
    model/bc/                  behaviour cloning on the same data (`--controller bc --model results/<name>/model/bc`)
    models/collision-0.05/ ... one per other share of Table I (each with its bc/)
    episodes/<evaluation>.csv  one row per scenario per evaluation
    table_*.csv, summary.md    the tables
    fig3_*.png, fig4_noise.png, training_loss.png, fcd/   figures and sumo-gui replays
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import yaml

from dt.dataset import share_of, write_json_atomic
from dt.config import BC_KIND, DT_KIND
from experiments import report
from experiments.config import ExperimentConfig, check_runnable, load_experiment, resolved
from experiments.plan import Evaluation, evaluations, model_kinds, model_stage
from experiments.process import WorkerPool
from experiments.simulate import worker_pool, write_episodes
from experiments.tables import needed_settings, needs_every_share


def config_hash(obj) -> str:
    """Hash of plain data (dataclasses included), independent of dict order."""
    data = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Hash of the suite's own Python source (aim, sumo_bridge, dt, experiments): what made a stage's output
    besides its config."""
    import aim
    import dt
    import experiments
    import sumo_bridge

    digest = hashlib.sha256()
    for package in (aim, dt, experiments, sumo_bridge):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root.parent)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


class Runner:
    def __init__(self, cfg: ExperimentConfig, out: Path, pool: WorkerPool | None, progress: bool = True) -> None:
        """`pool`: the run's SUMO workers (None: everything runs in this process)."""
        self.cfg, self.out, self.progress, self.pool = cfg, out, progress, pool
        self.workers = pool.workers if pool is not None else 1
        self.stages_file = out / "stages.json"
        self.stages: dict[str, str] = json.loads(self.stages_file.read_text()) if self.stages_file.is_file() else {}
        self.log: list[str] = []
        self.code = code_fingerprint()

    # ---- bookkeeping -------------------------------------------------------------------------------
    def _done(self, stage: str, key: str, output: Path) -> bool:
        done = self.stages.get(stage) == key and output.exists()
        made_by = self.stages.get(f"code:{stage}", "not recorded")
        if done and made_by != self.code:
            self.say(f"{stage}: reused, made by other code ({made_by}); a fresh --out makes it again with "
                     f"this code ({self.code})")
        return done

    def _start(self, stage: str, key: str, output: Path) -> None:
        """Mark a stage as begun from `key`; what an earlier config left in `output` is removed, what an
        interrupted run of the same config left is kept for the stage to resume from."""
        if self.stages.get(stage) not in (None, key, f"partial:{key}"):
            shutil.rmtree(output, ignore_errors=True)
        self._record(stage, f"partial:{key}")

    def _record(self, stage: str, key: str) -> None:
        self.stages[stage] = key
        if not key.startswith("partial:"):
            self.stages[f"code:{stage}"] = self.code
        write_json_atomic(self.stages, self.stages_file)

    def say(self, text: str) -> None:
        """A line for the terminal and for the summary's account of this run."""
        self.log.append(text)
        self.tell(text)

    def tell(self, text: str) -> None:
        """A line for the terminal only (each of selection's candidates: selection.json keeps them)."""
        if self.progress:
            print(text, flush=True)

    # ---- stages -----------------------------------------------------------------------------------
    def dataset_key(self) -> str:
        c = self.cfg
        d = replace(c.dataset, out_dir="")
        return config_hash({"env": c.env, "scenario": c.scenario, "aim": c.aim, "dataset": d})

    def make_dataset(self) -> Path:
        from experiments.generate import generate

        folder, key = self.out / "dataset", self.dataset_key()
        if not self._done("dataset", key, folder / "manifest.json"):
            self._start("dataset", key, folder)
            start = time.perf_counter()
            generate(self.cfg, folder, None, self.workers, progress=self.progress, pool=self.pool)
            self._record("dataset", key)
            self.say(f"dataset: {time.perf_counter() - start:.1f} s")
        return folder

    def model_key(self, share: float, kind: str = DT_KIND) -> str:
        c = self.cfg
        if kind == BC_KIND:
            return config_hash({"dataset": self.dataset_key(), "bc": c.bc, "train": c.train, "share": share})
        key = {"dataset": self.dataset_key(), "model": c.model, "train": c.train, "share": share}
        if c.dagger.rounds:  # offline-only runs keep the keys they had before DAgger existed
            key["dagger"] = c.dagger
        if c.selection.scenarios:  # and those without selection the keys they had before it
            key["selection"] = c.selection
        return config_hash(key)

    def train_model(self, share: float, dataset: Path, kind: str = DT_KIND) -> Path:
        """The model of `kind` for collision share `share`: the Decision Transformer (with its selection
        or DAgger rounds), or behaviour cloning on the same data and budget (the same windows, batch
        size, steps and seed of `train:`, its last iteration kept)."""
        from dt.train import train
        from experiments.dagger import train_with_dagger

        stage, sub = model_stage(self.cfg, share, kind)
        folder, c = self.out / sub, self.cfg
        key = self.model_key(share, kind)
        if self._done(stage, key, folder / "checkpoint" / "model.json"):
            return folder
        self._start(stage, key, folder)
        n_aim, collision_episodes = share_of(dataset, share)
        folder.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        if kind == BC_KIND:
            train(c.bc, c.train, dataset, folder,
                  {"bc": dataclasses.asdict(c.bc), "train": dataclasses.asdict(c.train)},
                  progress=False, collision_episodes=collision_episodes)
        else:
            train_with_dagger(c.model, c.train, c.dagger, c.env, c.scenario, c.aim, dataset, folder,
                              {"model": dataclasses.asdict(c.model), "train": dataclasses.asdict(c.train)},
                              workers=self.workers, progress=self.progress, collision_episodes=collision_episodes,
                              say=self.say, selection=c.selection, tell=self.tell, pool=self.pool)
        self._record(stage, key)
        self.say(f"{stage}: trained on {n_aim} AIM + {collision_episodes} collision episodes in "
                  f"{time.perf_counter() - start:.1f} s")
        return folder

    def evaluate(self, ev: Evaluation) -> pd.DataFrame:
        path = self.out / "episodes" / f"{ev.name}.csv"
        job_fields = {k: v for k, v in dataclasses.asdict(ev.job).items() if k != "model_path"}
        key = config_hash({"job": job_fields, "code": self.code,
                           "model": self.stages.get(ev.model_stage) if ev.model_stage else None})
        stage = f"episodes/{ev.name}"
        if not self._done(stage, key, path):
            path.parent.mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            write_episodes(ev.job, path, workers=self.workers, progress=self.progress, pool=self.pool)
            self._record(stage, key)
            self.say(f"{stage}: {ev.job.scenarios} episodes in {time.perf_counter() - start:.1f} s")
        return pd.read_csv(path)


def run_experiment(path: Path | str, out: Path | None = None, workers: int | None = None,
                   progress: bool = True, backend: str | None = None) -> Path:
    """Run the experiment file, its SUMO work on `backend` (default: the file's `backend:`); returns the
    results folder."""
    cfg = load_experiment(path)
    check_runnable(cfg)
    out = Path(out) if out is not None else Path("results") / cfg.name
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(_plain(resolved(cfg)), sort_keys=False))
    # one set of workers for the whole run (dataset, selection, DAgger, evaluations): each keeps its SUMO
    with worker_pool(workers, backend or cfg.backend) as pool:
        return _run(cfg, out, Runner(cfg, out, pool, progress))


def _run(cfg: ExperimentConfig, out: Path, runner: Runner) -> Path:
    start = time.perf_counter()
    dataset = runner.make_dataset()
    ev = cfg.evaluate
    shares = dict.fromkeys([ev.model_share, *(ev.collision_shares if needs_every_share(cfg) else ())])
    models = {share: {kind: runner.train_model(share, dataset, kind) for kind in model_kinds(cfg)} for share in shares}
    frames = {e.name: runner.evaluate(e) for e in evaluations(cfg, needed_settings(cfg), models)}
    report.write(cfg, out, frames, models[ev.model_share][DT_KIND], runner)
    runner.say(f"experiment {cfg.name}: {time.perf_counter() - start:.1f} s; results in {out}")
    return out


def _plain(data):
    if isinstance(data, dict):
        return {k: _plain(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_plain(v) for v in data]
    return data
