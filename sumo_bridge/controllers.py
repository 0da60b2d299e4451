"""The controllers that need no planner: everyone at full speed, random accelerations, and SUMO's own
right-of-way rules."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sumo_bridge.scenarios import STREAM_TAGS
from sumo_bridge.types import EpisodeContext, Observation


class Uncoordinated:
    """Every vehicle accelerates at the limit up to v_max and ignores the others (the collision data)."""

    name = "uncoordinated"
    drives = True
    junction_type = "priority"

    def reset(self, context: EpisodeContext) -> None:
        self._accels_mps2 = np.full(len(context.scenario.vehicles), context.accel_limit_mps2)
        self._accels_mps2.flags.writeable = False  # the same answer every step: made once, shared

    def act(self, obs: Observation) -> np.ndarray:
        return self._accels_mps2


class RandomController:
    """Uniform accelerations in [-limit, limit] for every vehicle every step, drawn from the scenario's own
    seed, so scenario i is the same random run each time: an adversary for the safety filter."""

    name = "random"
    drives = True
    junction_type = "priority"

    def reset(self, context: EpisodeContext) -> None:
        s = context.scenario
        self._accel_mps2 = context.accel_limit_mps2
        self._rng = np.random.default_rng(np.random.SeedSequence([0x4A4D, STREAM_TAGS.get(s.stream, 0), s.seed, s.index]))

    def act(self, obs: Observation) -> np.ndarray:
        return self._rng.uniform(-self._accel_mps2, self._accel_mps2, size=len(obs.status_codes))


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
