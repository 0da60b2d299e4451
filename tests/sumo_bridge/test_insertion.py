"""A vehicle SUMO does not insert on time is an error, never a shorter episode."""
from __future__ import annotations

import pytest

from sumo_bridge.errors import InsertionError
from sumo_bridge.scenarios import Scenario, VehicleSpec

pytestmark = pytest.mark.sumo


def test_a_vehicle_missing_at_its_entry_time_raises(make_env):
    env = make_env()
    scenario = Scenario("four_way", (VehicleSpec(0.0, "N", "S", 10.0), VehicleSpec(1.0, "E", "W", 10.0)))
    env.reset(scenario)
    env.session.remove(env.ids[1])  # the scheduled second vehicle never enters
    with pytest.raises(InsertionError, match=r"did not insert vehicle 1 \(E->W\) at 1.0 s"):
        for _ in range(20):
            env.step([0.0, 0.0])
