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


def test_a_vehicle_sumo_refuses_to_add_is_an_insertion_error(make_env):
    """Raised in a worker, SUMO's own exception could not even reach the parent (it does not pickle)."""
    env = make_env()
    route = next(iter(env.routes.values())).route_id
    with pytest.raises(InsertionError, match=r"SUMO refused vehicle fast on route .*too high for the departure edge"):
        env.session.add_vehicle("fast", route, 0, 20.0)
