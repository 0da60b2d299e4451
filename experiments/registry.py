"""Controllers by name: what `--controller` accepts."""
from __future__ import annotations

from collections.abc import Callable

from aim.manager import AimController, AimReplanController
from aim.optimal import OptimalController
from sumo_bridge.controllers import SumoRules, Uncoordinated
from sumo_bridge.errors import ConfigError
from sumo_bridge.types import Controller

CONTROLLERS: dict[str, Callable[[], Controller]] = {
    "uncoordinated": Uncoordinated,
    "aim": AimController,
    "aim-replan": AimReplanController,
    "optimal": OptimalController,
    "sumo-priority": lambda: SumoRules("sumo-priority", "priority"),
    "sumo-right-before-left": lambda: SumoRules("sumo-right-before-left", "right_before_left"),
    "sumo-allway-stop": lambda: SumoRules("sumo-allway-stop", "allway_stop"),
    "sumo-tls": lambda: SumoRules("sumo-tls", "traffic_light"),
}
BASELINES: tuple[str, ...] = tuple(CONTROLLERS)
"""The controllers the main job compares."""


def make_controller(name: str, model_path: str | None = None) -> Controller:
    """A controller by name; 'dt' needs the folder of a trained model."""
    if name == "dt":
        if model_path is None:
            raise ConfigError("controller 'dt' needs --model PATH (a training run or checkpoint folder)")
        from dt.policy import DTController

        return DTController(model_path)
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller '{name}' (known: {', '.join([*CONTROLLERS, 'dt'])})")
    return CONTROLLERS[name]()
