"""Experiment files: YAML that composes the component configs, validated on load.

Each top-level section fills one component's frozen dataclass; an unknown key, a wrong type or a value
the component refuses is a ConfigError naming the file, the key and what was expected.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from aim.manager import AimConfig
from dt.model import DTConfig
from dt.train import TrainConfig
from sumo_bridge.env import EnvConfig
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

    def __post_init__(self) -> None:
        if self.collision_free_per_combination < 0 or self.seed < 0:
            raise ConfigError("collision_free_per_combination and seed must be >= 0")
        if not 0 <= self.collision_share <= 10:
            raise ConfigError(f"collision_share must be in [0, 10], got {self.collision_share}")
        if self.shard_episodes < 1 or self.max_collision_tries < 1:
            raise ConfigError("shard_episodes and max_collision_tries must be >= 1")


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment file, resolved: every component's config with its defaults filled in."""

    name: str = "experiment"
    env: EnvConfig = field(default_factory=EnvConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    aim: AimConfig = field(default_factory=AimConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    model: DTConfig = field(default_factory=DTConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        if self.model.n_slots != self.scenario.n_vehicles:
            raise ConfigError(f"model.n_slots ({self.model.n_slots}) must equal scenario.n_vehicles "
                              f"({self.scenario.n_vehicles})")
        if abs(self.scenario.time_step_s - self.env.dt_s) > 1e-12:
            raise ConfigError(f"scenario.time_step_s ({self.scenario.time_step_s}) must equal env.dt_s "
                              f"({self.env.dt_s})")


_SCALARS: dict[str, tuple[type, ...]] = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}


def _build(cls: type, data: Any, where: str) -> Any:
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
            values[name] = _build(kind, value, key)
            continue
        allowed = _SCALARS[kind.__name__]
        if isinstance(value, bool) and kind is not bool or not isinstance(value, allowed):
            raise ConfigError(f"{key}: expected {kind.__name__}, got {value!r}")
        values[name] = float(value) if kind is float else value
    try:
        return cls(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def load_experiment(path: Path | str) -> ExperimentConfig:
    """Read and validate an experiment file; the experiment's name defaults to the file's stem."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"experiment file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{at}") from exc
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    data.setdefault("name", path.stem)
    return _build(ExperimentConfig, data, str(path))


def resolved(cfg: ExperimentConfig) -> dict[str, Any]:
    """The config as plain data, every default filled in: what is written beside outputs."""
    return dataclasses.asdict(cfg)
