"""The optimal schedule: enumeration and MILP agree; the executed schedule is safe in SUMO."""
from __future__ import annotations

import math

import numpy as np
import pytest

from aim.optimal import plan_position, position_plan
from aim.schedule import (
    Kinematics,
    accel_time_s,
    accel_times_s,
    ScheduleConfig,
    build_problem,
    conflict_stretches,
    solve_enumerate,
    solve_milp,
    vehicle_model,
)
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.netbuild import net_file
from sumo_bridge.routes import load_routes, route_id
from sumo_bridge.scenarios import ScenarioConfig, make_scenario

K = Kinematics(0.1, 13.89, 1.5, 5.0, 1.8)
CFG = ScheduleConfig()


@pytest.fixture(scope="module")
def four_way():
    routes = load_routes(net_file("four_way"), "four_way")
    return routes, conflict_stretches(list(routes.values()), K, CFG.tile_m)


def problem(four_way, n: int, index: int):
    routes, stretches = four_way
    sc = make_scenario("four_way", ScenarioConfig(n_vehicles=n), "test", 5, index)
    models = [vehicle_model(routes[route_id(v.origin, v.destination)], v.entry_time_s, 5.1, v.entry_speed_mps, K,
                            CFG.stop_margin_m) for v in sc.vehicles]
    return build_problem(models, stretches, K, CFG)


def test_crossing_routes_conflict_and_parallel_ones_do_not(four_way):
    _, stretches = four_way
    assert ("N_to_S", "W_to_E") in stretches and ("W_to_E", "N_to_S") in stretches
    assert ("N_to_S", "S_to_N") not in stretches  # opposite straight movements pass side by side


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_enumeration_and_milp_find_the_same_optimum(four_way, n):
    for index in range(12 if n < 6 else 4):
        p = problem(four_way, n, index)
        a, b = solve_enumerate(p), solve_milp(p)
        assert a.total_delay_s == pytest.approx(b.total_delay_s, abs=1e-4), (n, index)
        assert a.total_delay_s >= -1e-6


def test_milp_scales_to_twelve_vehicles(four_way):
    s = solve_milp(problem(four_way, 12, 0))
    assert len(s.times_s) == 12 and s.total_delay_s >= -1e-6


def test_position_plan_meets_the_line_at_the_scheduled_time(four_way):
    routes, _ = four_way
    vm = vehicle_model(routes["N_to_S"], 0.0, 5.1, 10.0, K, CFG.stop_margin_m)
    for when in (vm.earliest_s["fast"], (vm.earliest_s["fast"] + vm.latest_s["fast"]) / 2, vm.latest_s["fast"]):
        plan = position_plan(vm, "fast", when, K)
        assert plan_position(plan, when) == pytest.approx(vm.route.box_entry_m, abs=0.01)
    stop = position_plan(vm, "stop", vm.earliest_s["stop"] + 3.0, K)
    assert plan_position(stop, vm.earliest_s["stop"] + 2.0) == pytest.approx(vm.stop_line_m, abs=1e-6)
    assert not math.isinf(vm.earliest_s["stop"])


@pytest.mark.sumo
@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_executed_schedule_is_collision_free_and_beats_aim(network, sumo_pool):
    kw = dict(scenarios=40, seed=2, env=EnvConfig(network=network), scenario=ScenarioConfig(n_vehicles=5))
    opt, _ = simulate(SimulateJob(controller="optimal", **kw), progress=False, pool=sumo_pool)
    aim, _ = simulate(SimulateJob(controller="aim", **kw), progress=False, pool=sumo_pool)
    assert opt["collision"].sum() == 0 and not opt["stuck"].any()
    assert opt["max_abs_accel_mps2"].max() <= 1.5 + 1e-9
    assert opt["length_s"].mean() < aim["length_s"].mean()


def test_accel_times_are_the_scalar_formula_number_for_number():
    rng = np.random.default_rng(11)
    v0, dist = rng.uniform(0.0, 13.89, 500), rng.uniform(0.0, 150.0, 500)
    dist[:50] = np.maximum(0.0, (13.89 ** 2 - v0[:50] ** 2) / 3.0)  # exactly where the ramp ends
    dist[50:60] = 0.0
    many = accel_times_s(v0, dist, 1.5, 13.89)
    assert many.tolist() == [accel_time_s(a, d, 1.5, 13.89) for a, d in zip(v0.tolist(), dist.tolist())]
