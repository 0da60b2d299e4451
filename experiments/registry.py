"""Controllers by name: what `--controller` accepts. Any driving controller's name with `+filter` after
it is that controller behind the safety filter (`aim.safety`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

from aim.manager import AimController, AimReplanController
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
    "aim-replan": AimReplanController,
    "optimal": OptimalController,
    "sumo-priority": partial(SumoRules, "sumo-priority", "priority"),
    "sumo-right-before-left": partial(SumoRules, "sumo-right-before-left", "right_before_left"),
    "sumo-allway-stop": partial(SumoRules, "sumo-allway-stop", "allway_stop"),
    "sumo-tls": partial(SumoRules, "sumo-tls", "traffic_light"),
}
BASELINES: tuple[str, ...] = tuple(c for c in CONTROLLERS if c != "random")
"""The controllers `intersect baselines` compares."""


@dataclass(frozen=True)
class Traits:
    """What a controller says it is (see `Controller`), read off its class without building it."""

    drives: bool
    needs_model: bool = False
    batched: bool = False
    max_vehicles: int = MAX_VEHICLES
    continuous: bool = True


def _class_of(base: str) -> type:
    if base == "dt":
        from dt.policy import DTController

        return DTController
    if base not in CONTROLLERS:
        raise ConfigError(f"unknown controller '{base}' (known: {', '.join([*CONTROLLERS, 'dt'])}, each also "
                          f"as NAME{FILTER_SUFFIX})")
    factory = CONTROLLERS[base]
    return getattr(factory, "func", factory)  # a partial of a class, or the class


def traits(name: str) -> Traits:
    """A controller's traits by name; behind the filter it drives whatever it wraps."""
    base, filtered = split_filter(name)
    cls = _class_of(base)
    return Traits(drives=filtered or cls.drives, needs_model=getattr(cls, "needs_model", False),
                  batched=getattr(cls, "batched", False), max_vehicles=getattr(cls, "max_vehicles", MAX_VEHICLES),
                  continuous=getattr(cls, "continuous", True))


def make_batch_policy(name: str, model_path: str, target_return: float | None, ensemble_age_weight: float | None,
                      filter_cfg: FilterConfig = FilterConfig()):
    """The batch policy of a `batched` controller (the Decision Transformer), behind the filter if asked."""
    from dt.policy import BatchedDT

    policy = BatchedDT(model_path, target_return, ensemble_age_weight)
    return FilteredBatch(policy, filter_cfg) if split_filter(name)[1] else policy


def split_filter(name: str) -> tuple[str, bool]:
    """'aim+filter' -> ('aim', True); 'aim' -> ('aim', False)."""
    if name.endswith(FILTER_SUFFIX):
        return name[:-len(FILTER_SUFFIX)], True
    return name, False


def known_controller(name: str) -> bool:
    base, _ = split_filter(name)
    return base in CONTROLLERS or base == "dt"


def make_controller(name: str, model_path: str | None = None, filter_cfg: FilterConfig = FilterConfig()) -> Controller:
    """A controller by name; 'dt' needs the folder of a trained model; 'NAME+filter' wraps NAME in the
    safety filter."""
    base, filtered = split_filter(name)
    if filtered:
        return SafetyFilter(make_controller(base, model_path), filter_cfg)
    cls = _class_of(name)
    if getattr(cls, "needs_model", False):
        if model_path is None:
            raise ConfigError(f"controller '{name}' needs --model PATH (a training run or checkpoint folder)")
        return cls(model_path)
    return CONTROLLERS[name]()
