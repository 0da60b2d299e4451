"""Human-driven vehicles beside commanded ones, against real SUMO: what the bridge lets a controller do."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from experiments.simulate import SimulateJob, run_chunk
from sumo_bridge.env import EnvConfig
from sumo_bridge.episode import run_episode
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import Scenario, ScenarioConfig, VehicleSpec
from sumo_bridge.types import DRIVING, LEFT, WAITING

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


def _first_driving(rec, i: int) -> int:
    return next(t for t, o in enumerate(rec.observations) if o.status_codes[i] == DRIVING)


def _behind_a_slow_human(*more: tuple[float, str, str, bool]) -> Scenario:
    """A human driver entering north at 2 m/s, a commanded vehicle due 2 s behind it at 10 m/s, and `more`."""
    slow = VehicleSpec(0.0, "N", "S", 2.0, human=True)
    return Scenario("four_way", (slow, VehicleSpec(2.0, "N", "S", 10.0),
                                 *(VehicleSpec(t, o, d, 10.0, human=h) for t, o, d, h in more)))


@pytest.mark.parametrize("hold", [True, False])
def test_a_commanded_vehicle_due_right_behind_a_human_driver_waits_until_it_could_stop_behind_it(make_env, hold):
    """Entering at 10 m/s 2 s behind a human who entered at 2 m/s, braking at 1.5 m/s² it could not stop
    behind the human braking at 4.5: it waits at the entry until it could, and the wait counts in its delay."""
    env = make_env(hold_behind_humans=hold)
    rec = run_episode(env, Constant(0.0), _behind_a_slow_human())
    k = _first_driving(rec, 1)
    if not hold:
        assert k == 20
        return
    v, dt = env.cfg.vehicle, env.cfg.dt_s

    def braking_m(speed: float, decel: float) -> float:  # step by step, as the simulation brakes
        out = 0.0
        while speed > decel * dt - 1e-9:
            speed -= decel * dt
            out += speed * dt
        return out

    mine = v.length_m + 0.1 + braking_m(10.0, 1.5)  # its front at entry plus its braking

    def room(o) -> float:
        return o.route_pos[0] + braking_m(o.speed[0], v.emergency_decel_mps2) - v.length_m - v.min_gap_m

    before, then = rec.observations[k - 2], rec.observations[k - 1]  # it is let in one step before it appears
    assert k > 25 and room(before) < mine - 1e-6 and room(then) >= mine - 1e-6
    delays = env.delays_s()
    free = run_episode(env, Constant(0.0), _mixed((0.0, "N", "S", False))).metrics["mean_delay_s"]
    assert delays[1] >= (k - 20) * dt - 1e-9 + free and not rec.metrics["collision"]


def test_the_vehicles_after_a_held_one_on_its_arm_wait_behind_it(make_env):
    env = make_env()
    rec = run_episode(env, Constant(0.0), _behind_a_slow_human((4.0, "N", "E", True), (4.0, "E", "W", True)))
    held, behind, other_arm = (_first_driving(rec, i) for i in (1, 2, 3))
    assert held > 40 and behind > held and other_arm == 40
    gap_m = rec.observations[behind - 1].route_pos[1]
    assert gap_m >= env.cfg.entry_gate_m and not rec.metrics["collision"]


def test_a_commanded_vehicle_after_a_human_waits_until_it_could_stop_behind_the_commanded_one_ahead(make_env):
    """Everyone commanded brakes at the limit: vehicle 1, let in behind the slow human, stands 38 m along,
    where vehicle 2, entering at 10 m/s, could not stop behind it, so vehicle 2 never enters."""
    env = make_env(max_episode_s=30.0)
    rec = run_episode(env, Constant(-1.5), _behind_a_slow_human((4.0, "N", "S", False)))
    last = rec.observations[-1]
    need_m = 5.1 + 33.3 + 5.0 + 2.5  # vehicle 2's front at entry, its braking from 10 m/s, length, min gap
    assert last.status_codes == (LEFT, DRIVING, WAITING) and 30.0 < last.route_pos[1] < need_m
    assert rec.metrics["stuck"] and not rec.metrics["collision"]


def test_sumo_rules_let_every_vehicle_enter_on_time_behind_a_human_driver(make_env):
    from sumo_bridge.controllers import SumoRules

    rec = run_episode(make_env(), SumoRules("sumo-priority", "priority"), _behind_a_slow_human())
    assert _first_driving(rec, 1) == 20


@pytest.mark.parametrize("network, index", [("four_way", 8), ("three_way", 48), ("three_way", 80)])
def test_random_behind_the_filter_keeps_clear_of_the_vehicle_it_entered_behind_after_a_human(network, index):
    """Seed 4242, 8 vehicles, half the drivers human (sigma 0.5), noise 0.02. Scenario 8 (4-way): commanded
    vehicle 7 entered at 10 m/s 2 s behind human 6, who had slowed to 5 m/s behind a queue, and ran into it
    at 11.3 s whatever the filter did; so into human 6 in scenario 48 (3-way) at 9.8 s. In scenario 80
    (3-way), held only behind humans, commanded vehicle 7 entered behind commanded vehicle 6, at the back
    of a queue behind two crawling humans, and ran into it at 15.5 s. Each now waits at the entry until it
    could stop behind the vehicle ahead."""
    job = SimulateJob(controller="random+filter", scenarios=index + 1, seed=4242,
                      env=EnvConfig(network=network, speed_noise=0.02),
                      scenario=ScenarioConfig(n_vehicles=8, human_share=0.5, human_sigma=0.5))
    (row, _), = run_chunk(job, [index])
    assert row["humans"] == 3 and not row["collision"] and not row["stuck"] and row["vehicles_left"] == 8
