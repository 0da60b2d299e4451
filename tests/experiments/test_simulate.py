"""`experiments.simulate`: worker processes shared by several calls."""
from __future__ import annotations

import pandas as pd
import pytest

from experiments.simulate import SimulateJob, simulate, worker_pool
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError

pytestmark = pytest.mark.sumo


def _jobs() -> list[SimulateJob]:
    """Controllers and networks that make a worker switch its SUMO session and controllers."""
    return [SimulateJob(controller="aim", scenarios=8, seed=3),
            SimulateJob(controller="uncoordinated", scenarios=8, seed=3, env=EnvConfig(network="three_way")),
            SimulateJob(controller="sumo-priority", scenarios=8, seed=5),
            SimulateJob(controller="aim", scenarios=8, seed=3)]


def test_calls_sharing_a_pool_give_the_tables_of_separate_calls_in_the_same_processes():
    alone = [simulate(job, workers=2, progress=False)[0] for job in _jobs()]
    with worker_pool(2) as pool:
        shared = []
        for job in _jobs():
            shared.append(simulate(job, workers=2, progress=False, pool=pool)[0])
            pids = set(pool._processes)
            assert len(pids) == 2
            if len(shared) == 1:
                first = pids
            assert pids == first  # the same two processes served every call
    for a, b in zip(alone, shared):
        pd.testing.assert_frame_equal(a, b)
    assert alone[0]["controller"].eq("aim").all() and alone[1]["network"].eq("three_way").all()
    assert alone[1]["collision"].any() and not alone[0]["collision"].any()
    pd.testing.assert_frame_equal(shared[0], shared[3])  # a repeat after other work is the same


def test_a_pool_of_one_runs_here_and_a_bad_count_is_refused():
    with worker_pool(1) as pool:
        assert pool is None
        one = simulate(_jobs()[0], workers=1, progress=False, pool=pool)[0]
    pd.testing.assert_frame_equal(one, simulate(_jobs()[0], workers=2, progress=False)[0])
    with pytest.raises(ConfigError, match="workers must be >= 1"):
        with worker_pool(0):
            pass
