"""Controllers by name: what `--controller` accepts. Any driving controller's name with `+filter` after
it is that controller behind the safety filter (`aim.safety`)."""
from __future__ import annotations

from collections.abc import Callable

from aim.manager import AimController, AimReplanController
from aim.optimal import OptimalController
from aim.safety import FILTER_SUFFIX, FilterConfig, SafetyFilter
from sumo_bridge.controllers import RandomController, SumoRules, Uncoordinated
from sumo_bridge.errors import ConfigError
from sumo_bridge.types import Controller

CONTROLLERS: dict[str, Callable[[], Controller]] = {
    "uncoordinated": Uncoordinated,
    "random": RandomController,
    "aim": AimController,
    "aim-replan": AimReplanController,
    "optimal": OptimalController,
    "sumo-priority": lambda: SumoRules("sumo-priority", "priority"),
    "sumo-right-before-left": lambda: SumoRules("sumo-right-before-left", "right_before_left"),
    "sumo-allway-stop": lambda: SumoRules("sumo-allway-stop", "allway_stop"),
    "sumo-tls": lambda: SumoRules("sumo-tls", "traffic_light"),
}
BASELINES: tuple[str, ...] = tuple(c for c in CONTROLLERS if c != "random")
"""The controllers `intersect baselines` compares."""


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
    if name == "dt":
        if model_path is None:
            raise ConfigError("controller 'dt' needs --model PATH (a training run or checkpoint folder)")
        from dt.policy import DTController

        return DTController(model_path)
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller '{name}' (known: {', '.join([*CONTROLLERS, 'dt'])}, each also "
                          f"as NAME{FILTER_SUFFIX})")
    return CONTROLLERS[name]()
