"""Keeping out of human drivers' way: the reach bounds without SUMO, and AIM and the safety filter with
human drivers in SUMO (sigma 0 where a test needs a deterministic driver)."""
from __future__ import annotations

import numpy as np
import pytest

from aim.humans import NEVER, behind_leader, earliest_steps
from aim.safety import FilterConfig, Supervisor
from experiments.registry import make_controller
from experiments.simulate import SimulateJob, run_chunk, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.episode import run_episode
from sumo_bridge.scenarios import Scenario, ScenarioConfig, VehicleSpec
from sumo_bridge.types import DRIVING, WAITING, Observation


def test_earliest_steps_follow_full_acceleration_up_to_v_max():
    xs = np.array([0.0, 0.5, 10.0, 60.0])
    steps = earliest_steps(0.0, 10.0, 7, xs, 1.5, 0.1, 13.89)
    s, v, k, want = 0.0, 10.0, 0, []
    for x in xs:
        while s < x:
            v, k = min(v + 0.15, 13.89), k + 1
            s += v * 0.1
        want.append(7 + k)
    assert steps.tolist() == want


def test_behind_a_vehicle_that_will_not_go_on_the_box_is_out_of_reach():
    xs = np.array([80.0, 92.0, 95.0])
    own = np.array([10, 20, 22])
    stays = behind_leader(own, xs, 92.0, 5.0, lambda ys: np.where(ys > 91.5, NEVER, 0), 0.1, 13.89)
    assert stays.tolist() == [10, NEVER, NEVER]
    goes = behind_leader(own, xs, 92.0, 5.0, lambda ys: np.full(len(ys), 30), 0.1, 13.89)
    assert goes[0] == 30 and goes[1] == 30 and goes[2] == 30 + int(3.0 / 1.389)


def _crossing(human_entry_s: float) -> Scenario:
    """A commanded vehicle from the minor road and a human driver on the major road across its path."""
    return Scenario("four_way", (VehicleSpec(0.0, "N", "S", 10.0),
                                 VehicleSpec(human_entry_s, "W", "E", 10.0, human=True)))


@pytest.mark.sumo
@pytest.mark.parametrize("controller", ["aim", "uncoordinated+filter", "aim+filter"])
def test_a_commanded_vehicle_waits_for_a_human_crossing_its_path_and_only_then(controller, make_env):
    env = make_env()
    soon = run_episode(env, make_controller(controller), _crossing(0.5))
    later = run_episode(env, make_controller(controller), _crossing(12.0))
    for rec in (soon, later):
        assert not rec.metrics["collision"] and not rec.metrics["stuck"]
    box = env.vehicle_routes[0].box_entry_m

    def entered_box_s(rec, i):
        return next(o.time_s for o in rec.observations if o.status_codes[i] == DRIVING and o.route_pos[i] >= box)

    def slowest_before_box(rec):
        return min(o.speed[0] for o in rec.observations if o.status_codes[0] == DRIVING and o.route_pos[0] < box)

    # the human is due at the crossing first: the commanded vehicle slows and enters after it
    assert entered_box_s(soon, 0) > entered_box_s(soon, 1) and slowest_before_box(soon) < 5.0
    # the human is far behind: the commanded vehicle crosses at speed, before it
    assert entered_box_s(later, 0) < 12.0 and slowest_before_box(later) >= 10.0 - 1e-6


@pytest.mark.sumo
@pytest.mark.parametrize("controller", ["aim", "aim+filter", "random+filter"])
def test_coordinators_keep_out_of_human_drivers_way(controller):
    job = SimulateJob(controller=controller, scenarios=12, seed=3, batch=12,
                      scenario=ScenarioConfig(human_share=0.5, human_sigma=0.5),
                      filter=FilterConfig(check_invariant=True))
    episodes, _ = simulate(job, workers=1, progress=False)
    assert episodes.humans.sum() > 15
    assert not episodes.collision.any() and not episodes.stuck.any()


def test_aim_sends_on_a_vehicle_that_has_all_but_stopped_behind_a_queue_a_human_driver_led():
    """Scenario 291 of seed 20261222 on the 3-way net, a fifth of the drivers human (sigma 0.5): a commanded
    vehicle held behind its leader stood at 4e-10 m/s, and AIM granted it a plan creeping at that speed
    for 1,333 s (`stop_and_go`); stuck at 120 s before the fix."""
    job = SimulateJob(controller="aim", scenarios=300, seed=20261222, env=EnvConfig(network="three_way"),
                      scenario=ScenarioConfig(human_share=0.2, human_sigma=0.5))
    (row, _), = run_chunk(job, [291])
    assert row["humans"] == 1 and not row["stuck"] and row["vehicles_left"] == 5 and row["length_s"] < 60


@pytest.mark.sumo
def test_the_filter_lets_a_vehicle_cross_ahead_of_a_human_driver_queued_behind_a_waiting_one():
    """Scenario 291 of seed 20261222 on the 3-way net, half the drivers human (sigma 0.5): commanded vehicles
    0 (W->S) and 2 (E->S) stood at their lines with the box empty, a human driver behind each. Vehicle 0's
    tube was refused for the exit lane it shares with human 4, whose fastest future ignored that it stands
    behind vehicle 2; vehicle 2, whose AIM had no plan, never asked. Stuck at 120 s before the fix."""
    job = SimulateJob(controller="aim+filter", scenarios=300, seed=20261222, env=EnvConfig(network="three_way"),
                      scenario=ScenarioConfig(human_share=0.5, human_sigma=0.5))
    (row, _), = run_chunk(job, [291])
    assert row["humans"] == 3 and not row["collision"] and not row["stuck"] and row["vehicles_left"] == 5
    assert row["length_s"] < 60


def _queued_behind_a_waiting_vehicle(make_env):
    """Commanded 0 (W->S) and 1 (E->S) standing at their lines, human 2 (E->S) standing behind 1: the shape of
    the deadlock of seed 20261222, scenario 291, made by hand."""
    env = make_env("four_way")
    pairs = [("W", "S"), ("E", "S"), ("E", "S")]
    env.scenario = Scenario("four_way", tuple(VehicleSpec(0.0, o, d, 10.0, human=k == 2)
                                              for k, (o, d) in enumerate(pairs)))
    env.vehicle_routes = tuple(env.routes[f"{o}_to_{d}"] for o, d in pairs)
    ctx = env.context
    sup = Supervisor(FilterConfig())
    sup.reset(ctx)
    lines = [r.box_entry_m - 0.5 for r in ctx.routes]
    pos = (lines[0], lines[1], lines[1] - 7.5)
    zeros = (0.0,) * 3
    obs = Observation(10.0, zeros, zeros, zeros, zeros, ((0.0, 0.0),) * 3, pos, (DRIVING,) * 3)
    return sup, ctx, obs


@pytest.mark.sumo
def test_a_human_stuck_behind_a_waiting_vehicle_does_not_keep_another_from_the_exit_lane_they_share(make_env):
    sup, ctx, obs = _queued_behind_a_waiting_vehicle(make_env)
    sup.correct(obs, np.array([1.5, 0.0, 0.0]))
    assert sup.tubes[0] is not None and sup.tubes[1] is None
    fast, _ = sup.humans.track(2, 200, sup._earliest({}))
    assert fast.max() <= sup.lines[1] - ctx.vehicle_length_m + 0.1 + 1e-9  # behind vehicle 1's rear


@pytest.mark.sumo
def test_the_humans_a_grant_releases_must_keep_their_spacing_to_the_committed_vehicles_of_their_exit_lane(make_env):
    sup, ctx, obs = _queued_behind_a_waiting_vehicle(make_env)
    sup.correct(obs, np.array([0.0, 0.0, 0.0]))
    following = sup._earliest({1: sup._accelerating_tube(1)})
    n = 400
    exit_m = ctx.routes[0].box_exit_m + 20.0
    standing = np.full(n, exit_m)
    leaving = exit_m + ctx.v_max_mps * ctx.dt_s * np.arange(n)
    check = sup.humans._spaced_from_committed
    assert not check(2, following, lambda j: (standing, standing) if j == 0 else None, sup.spacing_m)
    assert check(2, following, lambda j: (leaving, leaving) if j == 0 else None, sup.spacing_m)
    assert check(2, following, lambda j: None, sup.spacing_m)
    assert check(2, sup._earliest({}), lambda j: (standing, standing) if j == 0 else None, sup.spacing_m)


@pytest.mark.sumo
def test_a_vehicle_kept_out_of_the_way_of_a_human_still_to_enter_goes_once_entry_has_closed(make_env):
    # continuous flow under noise: commanded N->E at its line, a human S->E due to enter at full speed, whose
    # earliest arrival in the box leaves the commanded tube no room; past `admit_until_s` it never enters
    env = make_env("four_way", speed_noise=0.03, max_in_area=5, admit_until_s=100.0)
    env.scenario = Scenario("four_way", (VehicleSpec(0.0, "N", "E", 10.0),
                                         VehicleSpec(1.0, "S", "E", 13.89, human=True)))
    env.vehicle_routes = (env.routes["N_to_E"], env.routes["S_to_E"])
    ctx = env.context
    assert ctx.continuous and ctx.admit_until_s == 100.0
    line = ctx.routes[0].box_entry_m - FilterConfig().stop_margin_m
    granted = []
    for time_s in (100.0, 100.3):
        assert ctx.entry_closed(time_s) == (time_s > 100.0 + ctx.dt_s)
        sup = Supervisor()
        sup.reset(ctx)
        obs = Observation(time_s, (0.0,) * 2, (0.0,) * 2, (0.0, 0.0), (0.0,) * 2, ((0.0, 0.0),) * 2, (line, 0.0),
                          (DRIVING, WAITING), human=(False, True))
        out = sup.correct(obs, np.array([1.5, 0.0]))
        granted.append(sup.tubes[0] is not None)
        assert out[0] == (1.5 if granted[-1] else 0.0)
    assert granted == [False, True]
