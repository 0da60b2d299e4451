"""Exact acceleration control and route geometry, against real SUMO."""
from __future__ import annotations

import numpy as np
import pytest

from sumo_bridge.scenarios import Scenario, VehicleSpec
from sumo_bridge.types import DRIVING

pytestmark = pytest.mark.sumo


@pytest.mark.parametrize("destination", ["S", "E", "W"], ids=["straight", "left", "right"])
def test_speed_follows_commanded_accelerations_exactly(make_env, destination):
    env = make_env()
    route = env.routes[f"N_to_{destination}"]
    rng = np.random.default_rng(11)
    obs = env.reset(Scenario("four_way", (VehicleSpec(0.0, "N", destination, 8.0),)))
    steps = 0
    while True:
        accel = rng.uniform(-2.0, 2.0, size=1)  # beyond the limit on purpose: it must be clipped
        expected_v = float(np.clip(obs.speed_mps[0] + np.clip(accel[0], -1.5, 1.5) * 0.1, 0.0, 13.89))
        expected_s = obs.route_pos_m[0] + expected_v * 0.1
        result = env.step(accel)
        obs = result.obs
        steps += 1
        if result.terminated:
            break
        assert obs.status[0] == DRIVING
        assert obs.speed_mps[0] == pytest.approx(expected_v, abs=1e-9)
        assert obs.route_pos_m[0] == pytest.approx(expected_s, abs=1e-9)
        # The polyline reproduces SUMO's position; the angle is the chord from back to front bumper.
        assert np.allclose(route.xy_at(obs.route_pos_m[0]), obs.state[0, :2], atol=1e-6)
        back, front = route.xy_at(obs.route_pos_m[0] - 5.0), route.xy_at(obs.route_pos_m[0])
        chord = np.degrees(np.arctan2(*(front - back))) % 360
        assert abs((chord - obs.angle_deg[0] + 180) % 360 - 180) < 1e-6
    assert steps > 100 and obs.status[0] == 2


def test_heading_in_state_is_counter_clockwise_from_east(make_env):
    env = make_env()
    obs = env.reset(Scenario("four_way", (VehicleSpec(0.0, "W", "E", 10.0), VehicleSpec(0.0, "S", "N", 10.0))))
    assert obs.state[:, 3] == pytest.approx([0.0, np.pi / 2])
    assert obs.state[0, 4:] == pytest.approx(env.routes["W_to_E"].destination_xy_m)


def test_vehicles_enter_where_the_context_says(make_env):
    env = make_env()
    obs = env.reset(Scenario("four_way", (VehicleSpec(0.0, "E", "W", 10.0),)))
    assert obs.route_pos_m[0] == pytest.approx(env.context.entry_pos_m, abs=1e-9)
    assert obs.speed_mps[0] == 10.0


def test_velocity_noise_scales_each_executed_speed_within_its_bound_reproducibly(make_env):
    env = make_env(speed_noise=0.02)
    scenario = Scenario("four_way", (VehicleSpec(0.0, "N", "S", 8.0), VehicleSpec(0.0, "W", "E", 8.0)), index=3)
    runs = []
    for _ in range(2):
        obs = env.reset(scenario)
        ratios, speeds = [], []
        for _ in range(60):
            commanded = np.clip(obs.speed_mps + 0.5 * 0.1, 0.0, 13.89)
            obs = env.step(np.full(2, 0.5)).obs
            ratios.extend(obs.speed_mps / commanded)
            speeds.append(obs.speed_mps.copy())
        runs.append(np.array(speeds))
        ratios = np.array(ratios)
        assert np.all(np.abs(ratios - 1.0) <= 0.02 + 1e-9)
        assert ratios.std() > 0.005  # drawn per vehicle per step, not a constant factor
    assert np.array_equal(runs[0], runs[1])  # the draws depend on the scenario only
