"""Controllers by name: the one place where `--controller`, the experiment files' lists and the
experiments find them, and the only module of `experiments/` that names one.

A name is one of
- a built-in (`CONTROLLERS`) or the trained model (`LEARNED`, built from `--model`);
- a controller an installed package registers in the entry-point group `intersect.controllers`;
- `package.module:ClassName`, imported from the Python path (the working folder first);
and any driving one may carry `+filter` to run behind the safety filter (`aim.safety`). What the
experiments need to know of a controller it says itself (`Traits`, read off its class). See
docs/controllers.md for a plug-in in ten lines.
"""
from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache, partial
from importlib.metadata import entry_points

from aim.manager import AimController, AimFcfsController, AimReplanController
from aim.optimal import OptimalController
from aim.safety import FILTER_SUFFIX, FilteredBatch, FilterConfig, SafetyFilter
from sumo_bridge.controllers import RandomController, SumoRules, Uncoordinated
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import MAX_VEHICLES
from sumo_bridge.types import Controller

CONTROLLERS: dict[str, Callable[[], Controller]] = {
    "uncoordinated": Uncoordinated,
    "random": RandomController,
    "aim": AimController,
    "aim-fcfs": AimFcfsController,
    "aim-replan": AimReplanController,
    "optimal": OptimalController,
    "sumo-priority": partial(SumoRules, "sumo-priority", "priority"),
    "sumo-right-before-left": partial(SumoRules, "sumo-right-before-left", "right_before_left"),
    "sumo-allway-stop": partial(SumoRules, "sumo-allway-stop", "allway_stop"),
    "sumo-tls": partial(SumoRules, "sumo-tls", "traffic_light"),
}
LEARNED = "dt"
"""The Decision Transformer: built from a trained model (`--model`)."""
CLONED = "bc"
"""Behaviour cloning, the DT's standard peer: an MLP trained on the same data in the same run."""
ENTRY_POINT_GROUP = "intersect.controllers"

# The roles the experiments give controllers, by default (each one a config field's default).
BASELINES: tuple[str, ...] = tuple(c for c in CONTROLLERS if c != "random")
"""The controllers `intersect baselines` compares."""
TABLE_BASELINES: tuple[str, ...] = ("aim", "optimal", "sumo-priority", "sumo-allway-stop", "sumo-tls")
"""`evaluate.baselines`: measured beside the trained model in every table."""
LEARNED_ROWS: tuple[str, ...] = (LEARNED, LEARNED + FILTER_SUFFIX, CLONED)
"""`evaluate.dt_controllers`: the trained model alone and behind the safety filter, and behaviour cloning."""
EXPERT = "aim"
"""`dataset.expert`: the collision-free controller of the data (the paper's AIM)."""
COLLISION_MAKER = "uncoordinated"
"""The controller of the dataset's collision episodes (everyone at full speed)."""
LABELLER = "aim-replan"
"""`dagger.expert`: labels the model's own states."""


@dataclass(frozen=True)
class Traits:
    """What a controller says it is, as class attributes of the same names (see `Controller`)."""

    drives: bool
    needs_model: bool = False
    batched: bool = False
    max_vehicles: int = MAX_VEHICLES
    continuous: bool = True
    labels_any_state: bool = False
    """Its command is a function of the state alone, so it can label states it did not drive to (DAgger)."""
    reference: bool = False
    """Table II compares the trained model with it scenario by scenario."""
    human_drivers: bool = True
    """It runs traffic with human drivers in it (Table VI); one that plans for commanded vehicles alone
    says False."""
    config_section: str | None = None
    """The experiment file's section its constructor takes (AIM: 'aim')."""
    model_kind: str | None = None
    """With `needs_model`: the kind of trained model it is built from ('dt' or 'bc')."""


def known_names() -> list[str]:
    """Every name `--controller` accepts without `+filter` (plug-ins by path aside)."""
    return [*CONTROLLERS, LEARNED, CLONED, *sorted(_entry_points())]


@cache
def _entry_points() -> dict[str, object]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


@cache
def controller_class(base: str) -> type:
    """The class behind a name without `+filter`; unknown or unimportable names are one-line errors."""
    if base in (LEARNED, CLONED):
        from dt.policy import BCController, DTController

        return DTController if base == LEARNED else BCController
    if base in CONTROLLERS:
        factory = CONTROLLERS[base]
        return getattr(factory, "func", factory)  # a partial of a class, or the class
    if base in _entry_points():
        return _checked(base, _load(base, _entry_points()[base].load))
    if ":" in base:
        return _checked(base, _load(base, partial(_by_path, base)))
    raise ConfigError(f"unknown controller '{base}' (known: {', '.join(known_names())}, or package.module:Class; "
                      f"each also as NAME{FILTER_SUFFIX})")


def _by_path(name: str) -> object:
    module, _, attr = name.partition(":")
    if os.getcwd() not in sys.path:  # as `python -m` would: a plug-in beside the user's files is found
        sys.path.insert(0, os.getcwd())
    return getattr(importlib.import_module(module), attr)


def _load(name: str, load: Callable[[], object]) -> object:
    try:
        return load()
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"controller '{name}' cannot be loaded: {exc}") from exc


def _checked(name: str, cls: object) -> type:
    missing = [a for a in ("name", "drives", "junction_type", "reset", "act") if not hasattr(cls, a)]
    if not isinstance(cls, type) or missing:
        raise ConfigError(f"controller '{name}' is not a controller class (missing: {', '.join(missing) or 'a class'})")
    return cls


def split_filter(name: str) -> tuple[str, bool]:
    """'aim+filter' -> ('aim', True); 'aim' -> ('aim', False)."""
    if name.endswith(FILTER_SUFFIX):
        return name[:-len(FILTER_SUFFIX)], True
    return name, False


def traits(name: str) -> Traits:
    """A controller's traits by name; behind the filter it drives whatever it wraps."""
    base, filtered = split_filter(name)
    cls = controller_class(base)
    values = {f: getattr(cls, f) for f in Traits.__dataclass_fields__ if hasattr(cls, f)}
    if filtered and not values.get("drives"):
        raise ConfigError(f"controller '{base}' leaves the driving to SUMO: there is nothing to filter")
    return Traits(**values)


def make_controller(name: str, model_path: str | None = None, filter_cfg: FilterConfig = FilterConfig(),
                    sections: Mapping[str, object] | None = None) -> Controller:
    """A controller by name. The trained model's needs its folder; one with a `config_section` is built
    from that section of `sections` (the experiment's), else with its defaults; 'NAME+filter' wraps
    NAME in the safety filter."""
    base, filtered = split_filter(name)
    if filtered:
        return SafetyFilter(make_controller(base, model_path, sections=sections), filter_cfg)
    t = traits(name)
    cls = controller_class(base)
    if t.needs_model:
        if model_path is None:
            raise ConfigError(f"controller '{name}' needs --model PATH (a training run or checkpoint folder)")
        return cls(model_path)
    factory = CONTROLLERS.get(base, cls)
    if t.config_section and sections and t.config_section in sections:
        return factory(sections[t.config_section])
    return factory()


def make_batch_policy(name: str, model_path: str, target_return: float | None, ensemble_age_weight: float | None,
                      filter_cfg: FilterConfig = FilterConfig()):
    """The batch policy of a `batched` controller (the Decision Transformer, behaviour cloning), behind the
    filter if asked."""
    from dt.policy import BatchedDT, check_kind

    policy = BatchedDT(model_path, target_return, ensemble_age_weight)
    check_kind(policy.info, traits(name).model_kind, model_path)
    return FilteredBatch(policy, filter_cfg) if split_filter(name)[1] else policy


def check_names(names: tuple[str, ...], key: str, want: Callable[[Traits], bool], what: str) -> None:
    """Each of a config list's names is a known controller with the traits its role needs."""
    for name in names:
        if not want(traits(name)):
            raise ConfigError(f"{key}: '{name}' is not {what}")
