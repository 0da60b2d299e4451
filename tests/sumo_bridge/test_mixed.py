"""Human-driven vehicles beside commanded ones, against real SUMO: what the bridge lets a controller do."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from experiments.simulate import SimulateJob, run_chunk
from sumo_bridge.episode import run_episode
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import Scenario, ScenarioConfig, VehicleSpec
from sumo_bridge.types import DRIVING, LEFT

pytestmark = pytest.mark.sumo


class Constant:
    """Commands one acceleration to every vehicle, human or not."""

    drives, junction_type = True, "priority"

    def __init__(self, accel_mps2: float) -> None:
        self.name, self.accel = f"constant {accel_mps2}", accel_mps2

    def reset(self, context) -> None:
        return None

    def act(self, obs) -> np.ndarray:
        return np.full(len(obs.status_codes), self.accel)


class HoldBefore:
    """Brakes every vehicle to a stop `stop_m` along its route and holds it there."""

    drives, junction_type, name = True, "priority", "hold"

    def __init__(self, stop_m: float) -> None:
        self.stop_m = stop_m

    def reset(self, context) -> None:
        return None

    def act(self, obs) -> np.ndarray:
        room = np.maximum(self.stop_m - np.array(obs.route_pos), 0.01)
        need = -np.array(obs.speed) ** 2 / (2 * room)
        return np.where(room < 60, np.clip(need, -1.5, 0.0), 0.0)


def _mixed(*vehicles: tuple[float, str, str, bool], sigma: float = 0.0) -> Scenario:
    return Scenario("four_way", tuple(VehicleSpec(t, o, d, 10.0, human=h) for t, o, d, h in vehicles), human_sigma=sigma)


def test_commands_to_a_human_driver_are_ignored_and_it_is_flagged(make_env):
    env = make_env()
    scenario = _mixed((0.0, "N", "S", True), (0.0, "E", "N", False))
    slow, fast = (run_episode(env, Constant(a), scenario) for a in (-1.5, 1.5))
    human = [[o.speed[0] for o in rec.observations] for rec in (slow, fast)]
    auto = [[o.speed[1] for o in rec.observations] for rec in (slow, fast)]
    n = min(len(human[0]), len(human[1]))
    assert human[0][:n] == human[1][:n] and max(human[0]) > 10.0  # SUMO drives it, whatever is commanded
    assert auto[0][:20] != auto[1][:20]
    assert all(o.human == (True, False) for o in fast.observations)
    assert fast.metrics["humans"] == 1


def test_a_human_driver_does_not_wait_for_a_commanded_vehicle_held_at_its_line(make_env):
    """A human on the minor road left to SUMO's right of way would wait for ever for the commanded
    vehicle held before the line on the major road (measured: 120 s); it does not yield to it."""
    env = make_env()
    rec = run_episode(env, HoldBefore(85.0), _mixed((0.0, "W", "E", False), (0.0, "N", "S", True)))
    last = rec.observations[-1]
    assert last.status_codes[1] == LEFT and last.status_codes[0] == DRIVING
    assert not rec.metrics["collision"]


def test_human_drivers_with_imperfection_repeat_whatever_ran_before(make_env):
    env = make_env()
    scenario = dataclasses.replace(_mixed((0.0, "N", "S", True), (1.0, "S", "N", True), (0.5, "E", "W", True),
                                          sigma=0.5), index=4)
    first = run_episode(env, Constant(0.0), scenario)
    run_episode(env, Constant(0.0), dataclasses.replace(scenario, index=9))  # other draws in between
    again = run_episode(env, Constant(0.0), scenario)
    speeds = [[o.speed for o in rec.observations] for rec in (first, again)]
    assert speeds[0] == speeds[1]
    calm = run_episode(env, Constant(0.0), dataclasses.replace(scenario, human_sigma=0.0))
    assert [o.speed for o in calm.observations] != speeds[0]  # sigma does change the drivers


def test_all_human_drivers_without_imperfection_are_sumo_priority():
    rows = {}
    for controller, share in (("sumo-priority", 0.0), ("aim", 1.0), ("uncoordinated", 1.0)):
        job = SimulateJob(controller=controller, scenarios=12, scenario=ScenarioConfig(human_share=share))
        rows[controller] = [r for r, _ in run_chunk(job, list(range(12)))]
    keys = ("length_s", "return", "collisions", "mean_delay_s", "stopped_share", "steps", "max_abs_accel_mps2")
    for name in ("aim", "uncoordinated"):
        assert [[r[k] for k in keys] for r in rows[name]] == [[r[k] for k in keys] for r in rows["sumo-priority"]]
        assert all(r["humans"] == 5 for r in rows[name])


def test_a_tiled_net_refuses_human_drivers():
    from sumo_bridge.batch import TiledEnvs

    tiled = TiledEnvs(dataclasses.replace(SimulateJob(controller="aim").env), 2)
    with pytest.raises(ConfigError, match="simulation of their own"):
        tiled.envs[0].begin(_mixed((0.0, "N", "S", True)))


def test_collisions_with_a_human_driver_are_counted_apart(make_env):
    env = make_env()
    rec = run_episode(env, Constant(1.5), _mixed((0.0, "N", "S", False), (0.0, "W", "E", True)))
    assert rec.metrics["collision"] and rec.metrics["collision_with_human"]
    rec = run_episode(env, Constant(1.5), _mixed((0.0, "N", "S", False), (0.0, "W", "E", False)))
    assert rec.metrics["collision"] and not rec.metrics["collision_with_human"]


def test_the_delays_of_the_commanded_vehicles_and_of_the_human_drivers_are_reported_apart(make_env):
    env = make_env()
    both = run_episode(env, Constant(0.5), _mixed((0.0, "N", "S", True), (0.0, "S", "N", False))).metrics
    auto = run_episode(env, Constant(0.5), _mixed((0.0, "S", "N", False))).metrics  # the same vehicles alone:
    human = run_episode(env, Constant(0.5), _mixed((0.0, "N", "S", True))).metrics  # their paths never meet
    assert both["mean_delay_automated_s"] == auto["mean_delay_s"] > 0  # a third of the free flow's acceleration
    assert both["mean_delay_human_s"] == human["mean_delay_s"] != auto["mean_delay_s"]
    assert both["mean_delay_s"] == pytest.approx((auto["mean_delay_s"] + human["mean_delay_s"]) / 2)
    assert np.isnan(auto["mean_delay_human_s"]) and np.isnan(human["mean_delay_automated_s"])
