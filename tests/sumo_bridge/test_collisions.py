"""Both collision checks on constructed encounters in real SUMO."""
from __future__ import annotations

import numpy as np
import pytest

from sumo_bridge.episode import run_episode
from sumo_bridge.geometry import footprint_corners, rectangle_distance
from sumo_bridge.scenarios import Scenario, VehicleSpec
from sumo_bridge.types import DRIVING

pytestmark = pytest.mark.sumo
SPEED = 10.0


class ConstantSpeed:
    name, drives, junction_type = "constant", True, "priority"

    def reset(self, context):
        pass

    def act(self, obs):
        return np.zeros(obs.status.shape)


def crossing(delay_s: float) -> Scenario:
    """North-to-south and west-to-east straight through; the second enters `delay_s` later."""
    return Scenario("four_way", (VehicleSpec(0.0, "N", "S", SPEED), VehicleSpec(delay_s, "W", "E", SPEED)))


def min_gap_m(observations) -> float:
    best = np.inf
    for o in observations:
        if np.all(o.status == DRIVING):
            a, b = footprint_corners(o.state[:, :2], o.angle_deg, 5.0, 1.8)
            best = min(best, rectangle_distance(a, b))
    return best


def predicted_min_gap_m(env, delay_s: float) -> float:
    """Closest approach of the two at constant speed, from route geometry alone."""
    routes = env.routes["N_to_S"], env.routes["W_to_E"]
    best = np.inf
    for t in np.arange(0, 25, 0.1):
        s = [5.1 + SPEED * t, 5.1 + SPEED * (t - delay_s)]
        if s[1] < 5.1:
            continue
        corners = [footprint_corners(r.xy_at(si)[None], np.degrees(np.arctan2(*(r.xy_at(si) - r.xy_at(si - 5)))),
                                     5.0, 1.8)[0] for r, si in zip(routes, s)]
        best = min(best, rectangle_distance(*corners))
    return best


def test_crossing_collision_is_found_by_both_checks(make_env):
    env = make_env()
    rec = run_episode(env, ConstantSpeed(), crossing(0.0))
    assert rec.metrics["collision_sumo"] and rec.metrics["collision_geometric"]
    assert rec.rewards[-1] < 0  # the collision penalty
    assert rec.metrics["vehicles_left"] == 0  # the episode ended at the collision


def test_near_miss_is_found_by_neither(make_env):
    env = make_env()
    delay = next(d for d in np.arange(0.1, 3.0, 0.1) if predicted_min_gap_m(env, d) > 0.5)
    rec = run_episode(env, ConstantSpeed(), crossing(round(float(delay), 1)))
    gap = min_gap_m(rec.observations)
    assert 0.5 < gap < 1.5, gap
    assert not rec.metrics["collision_sumo"] and not rec.metrics["collision_geometric"]
    assert rec.metrics["vehicles_left"] == 2
