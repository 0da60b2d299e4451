"""The controllers that need no planner: everyone at full speed, and SUMO's own right-of-way rules."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sumo_bridge.types import EpisodeContext, Observation


class Uncoordinated:
    """Every vehicle accelerates at the limit up to v_max and ignores the others (the collision data)."""

    name = "uncoordinated"
    drives = True
    junction_type = "priority"

    def reset(self, context: EpisodeContext) -> None:
        self._accel_mps2 = context.accel_limit_mps2

    def act(self, obs: Observation) -> np.ndarray:
        return np.full(len(obs.status_codes), self._accel_mps2)


@dataclass
class SumoRules:
    """No Python control: SUMO's driver model and the junction's right-of-way rule move the vehicles."""

    name: str
    junction_type: str
    drives: bool = False

    def reset(self, context: EpisodeContext) -> None:
        return None

    def act(self, obs: Observation) -> np.ndarray:
        return np.zeros(obs.status.shape)
