"""SUMO's own right-of-way baselines: safe and never stuck; the uncoordinated run: not safe."""
from __future__ import annotations

import pytest

from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig

pytestmark = [pytest.mark.sumo, pytest.mark.slow]


@pytest.mark.parametrize("network", ["four_way", "three_way"])
@pytest.mark.parametrize("controller", ["sumo-priority", "sumo-right-before-left", "sumo-allway-stop", "sumo-tls"])
def test_sumo_native_baseline_is_collision_free_and_never_stuck(network, controller, sumo_pool):
    job = SimulateJob(controller=controller, scenarios=100, env=EnvConfig(network=network))
    episodes, _ = simulate(job, progress=False, pool=sumo_pool)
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


def test_baselines_with_human_drivers_leave_out_those_that_command_every_vehicle(tmp_path):
    import pandas as pd

    from tests.cli import intersect

    done = intersect("baselines", "--scenarios", "1", "--human-share", "0.5", "--workers", "1", "--out",
                     str(tmp_path / "out"), "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "left out, as they plan for commanded vehicles alone: aim-replan, optimal" in done.stdout
    ran = set(pd.read_csv(tmp_path / "out" / "episodes.csv")["controller"])
    assert {"aim", "sumo-priority", "uncoordinated"} <= ran and not {"optimal", "aim-replan"} & ran
