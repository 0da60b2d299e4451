"""Many episodes on copies of a tiled net give what each gives alone."""
from __future__ import annotations

import numpy as np
import pytest

from aim.manager import AimController
from sumo_bridge.batch import TiledEnvs, run_batched
from sumo_bridge.controllers import Uncoordinated
from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.episode import run_episode
from sumo_bridge.scenarios import ScenarioConfig, make_scenario

pytestmark = pytest.mark.sumo


class PerSlot:
    """A batch policy made of one ordinary controller per slot."""

    def __init__(self, make):
        self.make, self.controllers = make, {}

    def reset_slot(self, slot, context):
        self.controllers[slot] = self.make()
        self.controllers[slot].reset(context)

    def act_batch(self, slots, observations):
        return [self.controllers[s].act(o) for s, o in zip(slots, observations)]


@pytest.mark.parametrize("make", [Uncoordinated, AimController], ids=["uncoordinated", "aim"])
def test_tiled_episodes_match_single_ones(make):
    scenarios = [make_scenario("four_way", ScenarioConfig(), "test", 9, i) for i in range(10)]
    tiled = run_batched(TiledEnvs(EnvConfig(), copies=4), PerSlot(make), scenarios)
    env = IntersectionEnv(EnvConfig())
    single = [run_episode(env, make(), s) for s in scenarios]
    for a, b in zip(tiled, single):
        for key in ("length_s", "collision", "collision_sumo", "collision_geometric", "steps", "vehicles_left"):
            assert a.metrics[key] == b.metrics[key], key
        assert a.metrics["return"] == pytest.approx(b.metrics["return"], rel=1e-12)
        assert np.allclose(a.observations[-1].state, b.observations[-1].state)
