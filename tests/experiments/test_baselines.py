"""SUMO's own right-of-way baselines: safe and never stuck; the uncoordinated run: not safe."""
from __future__ import annotations

import pytest

from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig

pytestmark = [pytest.mark.sumo, pytest.mark.slow]


@pytest.mark.parametrize("network", ["four_way", "three_way"])
@pytest.mark.parametrize("controller", ["sumo-priority", "sumo-right-before-left", "sumo-allway-stop", "sumo-tls"])
def test_sumo_native_baseline_is_collision_free_and_never_stuck(network, controller):
    job = SimulateJob(controller=controller, scenarios=100, env=EnvConfig(network=network))
    episodes, _ = simulate(job, workers=2, progress=False)
    assert len(episodes) == 100
    assert episodes["collision"].sum() == 0
    assert not episodes["stuck"].any() and (episodes["vehicles_left"] == 5).all()
    assert episodes["length_s"].max() < job.env.max_episode_s


@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_uncoordinated_collides_often(network):
    episodes, _ = simulate(SimulateJob(controller="uncoordinated", scenarios=100, env=EnvConfig(network=network)),
                           workers=1, progress=False)
    assert episodes["collision"].mean() > 0.2
    assert (episodes["collision_geometric"] | ~episodes["collision_sumo"]).all()
