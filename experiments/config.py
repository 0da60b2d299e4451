"""Experiment files: YAML that composes the component configs, validated on load.

Each top-level section fills one component's frozen dataclass; an unknown key, a wrong type or a value
the component refuses is a ConfigError naming the file, the key and what was expected.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from aim.manager import AimConfig
from dt.dataset import MAX_EPISODES
from aim.safety import FilterConfig
from experiments.dagger import DaggerConfig
from experiments.process import BACKENDS
from experiments.registry import EXPERT, LEARNED_ROWS, TABLE_BASELINES, check_names, traits
from experiments.selection import SelectionConfig
from experiments.simulate import MAX_SCENARIOS
from experiments.tables import TABLES, needed_settings, needs_every_share
from networks import NETWORKS
from dt.config import DT_KIND, BCConfig, DTConfig, TrainConfig
from sumo_bridge.env import EnvConfig, check_scenario
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig


@dataclass(frozen=True)
class DatasetConfig:
    """What `intersect generate` writes: AIM episodes plus a share of collision episodes."""

    out_dir: str = "datasets/default"
    """Folder of the dataset (relative paths are relative to the working directory)."""
    collision_free_per_combination: int = 500
    """AIM episodes per entry combination (the paper: 500 x 1,024 = 512,000)."""
    collision_share: float = 0.10
    """Collision episodes as a fraction of the collision-free ones (the paper: 0.05, 0.10, 0.20)."""
    seed: int = 0
    shard_episodes: int = 1000
    """Episodes per shard file set; the unit of parallel work and of resuming."""
    max_collision_tries: int = 200
    """Uncoordinated scenarios tried per collision episode before giving up."""
    episodes: int = 0
    """0: collision_free_per_combination episodes per entry combination; else this many episodes in
    all, with the same collision share (for small datasets)."""
    expert: str = EXPERT
    """The collision-free controller of the data: 'aim' (the paper's), 'aim-replan' (AIM rebuilt from
    the state every step, so its actions are a function of the state), or any driving controller."""

    def __post_init__(self) -> None:
        check_names((self.expert,), "dataset.expert", lambda t: t.drives and not t.needs_model,
                    "a driving controller that needs no trained model")
        if self.collision_free_per_combination < 0 or self.seed < 0:
            raise ConfigError("collision_free_per_combination and seed must be >= 0")
        if not 0 <= self.collision_share <= 10:
            raise ConfigError(f"collision_share must be in [0, 10], got {self.collision_share}")
        if self.episodes < 0:
            raise ConfigError(f"episodes must be >= 0, got {self.episodes}")
        if self.shard_episodes < 1 or self.max_collision_tries < 1:
            raise ConfigError("shard_episodes and max_collision_tries must be >= 1")


@dataclass(frozen=True)
class EvaluateConfig:
    """What `intersect run` measures after training: the paper's tables, every controller on the same
    scenarios."""

    tables: tuple[str, ...] = tuple(TABLES)
    """The tables `intersect run` makes (`experiments.tables.TABLES`: the paper's I-V)."""
    scenarios: int = 100
    """Held-out test scenarios per table (Table II: as many drawn from the training distribution)."""
    seed: int = 0
    """Seed of the test scenarios."""
    train_seed: int = 1
    """Seed of Table II's scenarios: the training stream's distribution, other draws than the dataset's."""
    collision_shares: tuple[float, ...] = (0.0, 0.05, 0.10, 0.20)
    """Table I: one Decision Transformer per share (collision episodes per AIM episode)."""
    model_share: float = 0.10
    """The share of the model used in Tables II, III and V (its model is results/<name>/model)."""
    baselines: tuple[str, ...] = TABLE_BASELINES
    """Measured beside the Decision Transformer in every table (any controller, `NAME+filter` too)."""
    dt_controllers: tuple[str, ...] = LEARNED_ROWS
    """The rows of the run's trained models: 'dt' alone and behind the safety filter, and 'bc' (behaviour
    cloning, trained beside each DT); the first one is the model of Table II's groups and of the
    figures, and must be built from the DT."""
    continuous_remove_collided: bool = True
    """Table IV: a collision takes its vehicles out and the run goes on (per-vehicle rates); else it ends
    the run."""
    speed_noise: float = 0.02
    """Table III: u_max of the velocity noise."""
    continuous_s: float = 300.0
    """Table IV: vehicles keep arriving for this long [s]; those not let in by then never enter."""
    continuous_episodes: int = 10
    """Table IV: continuous-flow episodes per controller."""
    arrival_rate_vps: float = 0.5
    """Table IV: Poisson arrivals over all arms [vehicles/s] (above what the area can serve)."""
    max_in_area: int = 5
    """Table IV: at most this many vehicles in the network at once."""
    batch: int = 50
    """Decision Transformer episodes played at once, one SUMO worker per batch (100 scenarios: 2 workers
    busy on 2 cores)."""
    target_return: float = 0.0
    """Initial return-to-go of the Decision Transformer; 0: the mean return of its training episodes."""
    human_shares: tuple[float, ...] = (0.0, 0.2, 0.5, 1.0)
    """Table VI: its rows, the probability that a vehicle is human-driven (on the test scenarios)."""
    human_sigma: float = 0.5
    """Table VI: the human drivers' imperfection (SUMO's sigma; 0.5 is SUMO's default)."""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.tables) - set(TABLES))
        if unknown:
            raise ConfigError(f"tables: unknown table '{unknown[0]}' (known: {', '.join(TABLES)})")
        if self.scenarios < 1 or self.batch < 1:
            raise ConfigError(f"scenarios and batch must be >= 1, got {self.scenarios}, {self.batch}")
        if max(self.scenarios, self.continuous_episodes) > MAX_SCENARIOS:
            raise ConfigError(f"scenarios must be at most {MAX_SCENARIOS:,}, got "
                              f"{max(self.scenarios, self.continuous_episodes):,}")
        if self.seed < 0 or self.train_seed < 0:
            raise ConfigError("seed and train_seed must be >= 0")
        if not self.collision_shares or any(not 0 <= c <= 10 for c in self.collision_shares):
            raise ConfigError(f"collision_shares must be a non-empty list of values in [0, 10], "
                              f"got {list(self.collision_shares)}")
        if not 0 <= self.speed_noise < 1:
            raise ConfigError(f"speed_noise must be in [0, 1), got {self.speed_noise}")
        if self.continuous_s <= 0 or self.arrival_rate_vps <= 0 or self.continuous_episodes < 1 or self.max_in_area < 1:
            raise ConfigError("continuous_s and arrival_rate_vps must be > 0, continuous_episodes and max_in_area >= 1")
        if self.target_return < 0:
            raise ConfigError(f"target_return must be >= 0, got {self.target_return}")
        if (not self.human_shares or any(not 0 <= p <= 1 for p in self.human_shares)
                or len(set(self.human_shares)) < len(self.human_shares)):
            raise ConfigError(f"human_shares must be a non-empty list of distinct values in [0, 1], got "
                              f"{list(self.human_shares)}")
        if not 0 <= self.human_sigma <= 1:
            raise ConfigError(f"human_sigma must be in [0, 1], got {self.human_sigma}")
        check_names(self.baselines, "baselines", lambda t: not t.needs_model, "a controller that needs no model")
        if not self.dt_controllers:
            raise ConfigError("dt_controllers must name at least one controller built from the trained model")
        check_names(self.dt_controllers, "dt_controllers", lambda t: t.needs_model,
                    "a controller built from the run's trained models (dt, dt+filter, bc)")
        if traits(self.dt_controllers[0]).model_kind != DT_KIND:
            raise ConfigError(f"dt_controllers: the first, '{self.dt_controllers[0]}', must be built from the Decision "
                              f"Transformer (dt or dt+filter): Table II's groups and the figures are its")


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment file, resolved: every component's config with its defaults filled in."""

    name: str = "experiment"
    env: EnvConfig = field(default_factory=EnvConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    aim: AimConfig = field(default_factory=AimConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    model: DTConfig = field(default_factory=DTConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    """The behaviour-cloning MLP trained beside each DT when `evaluate.dt_controllers` names 'bc'."""
    train: TrainConfig = field(default_factory=TrainConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    backend: str = "local"
    """Where the SUMO workers run: 'local' (this machine's processes) or 'ray' (a Ray cluster, found by
    RAY_ADDRESS; the `ray` extra). `--backend` overrides it; results do not depend on it."""

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend: unknown backend '{self.backend}' (known: {', '.join(BACKENDS)})")
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.name):
            raise ConfigError(f"name must be a plain name (letters, digits, '.', '_', '-'; it names the "
                              f"results folder), got '{self.name}'")
        total = sum(episode_counts(self))
        if total > MAX_EPISODES:
            raise ConfigError(f"dataset: {total:,} episodes, more than the limit of {MAX_EPISODES:,} "
                              f"(collision_free_per_combination x {_combinations(self):,} entry combinations, "
                              f"with collision_share more)")
        if self.bc.n_slots != self.model.n_slots or self.bc.accel_limit_mps2 != self.model.accel_limit_mps2:
            raise ConfigError(f"bc.n_slots and bc.accel_limit_mps2 ({self.bc.n_slots}, {self.bc.accel_limit_mps2}) "
                              f"must equal model's ({self.model.n_slots}, {self.model.accel_limit_mps2})")
        if self.model.n_slots != self.scenario.n_vehicles:
            raise ConfigError(f"model.n_slots ({self.model.n_slots}) must equal scenario.n_vehicles "
                              f"({self.scenario.n_vehicles})")
        if self.selection.scenarios and self.selection.first_iteration > self.train.iterations:
            raise ConfigError(f"selection.first_iteration ({self.selection.first_iteration}) exceeds "
                              f"train.iterations ({self.train.iterations})")
        if abs(self.scenario.time_step_s - self.env.dt_s) > 1e-12:
            raise ConfigError(f"scenario.time_step_s ({self.scenario.time_step_s}) must equal env.dt_s "
                              f"({self.env.dt_s})")
        check_scenario(self.env, self.scenario)
        if self.scenario.human_share > 0 or ("VI" in self.evaluate.tables and any(self.evaluate.human_shares)):
            self._check_human_bounds()
        experts = {"dataset.expert": self.dataset.expert, **({"dagger.expert": self.dagger.expert}
                                                             if self.dagger.rounds else {})}
        for key, name in experts.items():
            if self.scenario.n_vehicles > traits(name).max_vehicles:
                raise ConfigError(f"{key} '{name}' drives at most {traits(name).max_vehicles} vehicles, got "
                                  f"scenario.n_vehicles {self.scenario.n_vehicles}")
        if self.scenario.human_share > 0:  # the experts then drive beside human drivers
            for key, name in experts.items():
                if not traits(name).human_drivers:
                    raise ConfigError(f"{key} '{name}' plans for commanded vehicles alone: it cannot drive "
                                      f"with scenario.human_share {self.scenario.human_share}")

    def _check_human_bounds(self) -> None:
        """AIM and the filter keep out of the way of human drivers within their assumed bounds (the sections
        with `human_accel_mps2`), so those must cover the drivers' vehicle type: its accel and emergency decel."""
        v = self.env.vehicle
        for key in (f.name for f in dataclasses.fields(self)):
            section = getattr(self, key)
            if not hasattr(section, "human_accel_mps2"):
                continue
            if section.human_accel_mps2 < v.accel_mps2 or section.human_decel_mps2 < v.emergency_decel_mps2:
                raise ConfigError(f"{key}.human_accel_mps2 and {key}.human_decel_mps2 ({section.human_accel_mps2}, "
                                  f"{section.human_decel_mps2}) must be at least the human drivers' "
                                  f"env.vehicle.accel_mps2 and emergency_decel_mps2 ({v.accel_mps2}, "
                                  f"{v.emergency_decel_mps2}): the coordinators plan for human drivers within them")


_SCALARS: dict[str, tuple[type, ...]] = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}


def build_section(cls: type, data: Any, where: str) -> Any:
    """An instance of dataclass `cls` from a mapping, checking keys and scalar types."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(fields)})")
    values = {}
    for name, value in data.items():
        kind = hints[name]
        key = f"{where}.{name}"
        if dataclasses.is_dataclass(kind):
            values[name] = build_section(kind, value, key)
            continue
        if typing.get_origin(kind) is tuple:
            values[name] = _sequence(typing.get_args(kind)[0], value, key)
            continue
        allowed = _SCALARS[kind.__name__]
        if isinstance(value, bool) and kind is not bool or not isinstance(value, allowed):
            raise ConfigError(f"{key}: expected {kind.__name__}, got {value!r}")
        if kind is float and not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        values[name] = float(value) if kind is float else value
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _sequence(kind: type, value: Any, key: str) -> tuple:
    """A YAML list of scalars of `kind` as a tuple."""
    if not isinstance(value, list):
        raise ConfigError(f"{key}: expected a list of {kind.__name__}, got {value!r}")
    allowed = _SCALARS[kind.__name__]
    for item in value:
        if isinstance(item, bool) and kind is not bool or not isinstance(item, allowed):
            raise ConfigError(f"{key}: expected a list of {kind.__name__}, got {item!r} in it")
        if kind is float and not math.isfinite(item):
            raise ConfigError(f"{key}: expected a list of finite numbers, got {item!r} in it")
    return tuple(float(v) if kind is float else v for v in value)


class _DuplicateKey(yaml.YAMLError):
    pass


class _StrictLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (YAML merges it silently)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise _DuplicateKey(f"duplicate key '{key}' (line {key_node.start_mark.line + 1})")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_experiment(path: Path | str) -> ExperimentConfig:
    """Read and validate an experiment file; the experiment's name defaults to the file's stem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"experiment file not found: {path}")
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_StrictLoader)
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (expected UTF-8 YAML)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read experiment file {path}: {exc.strerror or exc}") from exc
    except _DuplicateKey as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{at}") from exc
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    data.setdefault("name", path.stem)
    return build_section(ExperimentConfig, data, str(path))


def _combinations(cfg: ExperimentConfig) -> int:
    return len(NETWORKS[cfg.env.network].arms) ** cfg.scenario.n_vehicles


def episode_counts(cfg: ExperimentConfig, episodes: int | None = None) -> tuple[int, int]:
    """The dataset's (collision-free, collision) episode counts; `episodes` (`--episodes`) rescales the
    total, keeping the collision share."""
    d = cfg.dataset
    if episodes is not None and not 1 <= episodes <= MAX_EPISODES:
        raise ConfigError(f"--episodes must be at least 1 and at most {MAX_EPISODES:,}, got {episodes:,}")
    episodes = episodes if episodes is not None else (d.episodes or None)
    if episodes is not None:
        n_free = int(round(episodes / (1 + d.collision_share)))
        return n_free, episodes - n_free
    n_free = d.collision_free_per_combination * _combinations(cfg)
    return n_free, int(round(n_free * d.collision_share))


def check_runnable(cfg: ExperimentConfig) -> None:
    """What `intersect run` needs beyond a valid file: a dataset with enough collision episodes."""
    ev = cfg.evaluate
    needed = max((*ev.collision_shares, ev.model_share) if needs_every_share(cfg) else (ev.model_share,))
    if needed > cfg.dataset.collision_share + 1e-12:
        raise ConfigError(f"{cfg.name}: evaluate needs a collision share of {needed}, dataset.collision_share "
                          f"is {cfg.dataset.collision_share}")
    if "continuous" in needed_settings(cfg) and ev.max_in_area > cfg.model.n_slots:
        raise ConfigError(f"{cfg.name}: evaluate.max_in_area ({ev.max_in_area}) exceeds the model's "
                          f"{cfg.model.n_slots} vehicle slots")


def resolved(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config as plain data, every default filled in: what is written beside outputs."""
    return dataclasses.asdict(cfg)
