"""AIM's planning pieces without SUMO, and the manager end to end in SUMO."""
from __future__ import annotations

import numpy as np
import pytest

from aim.manager import (AimConfig, Plan, ReservationTable, keeps_distance, offer_grid, plans_windows, play_forward,
                         slow_profiles, stop_and_go, tile_cells)
from aim.tiles import RouteCoverage
from experiments.simulate import SimulateJob, simulate
from sumo_bridge.env import EnvConfig
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig


def test_play_forward_uses_the_simulator_integration():
    v, s = play_forward(10.0, 10.0, 10.0, 60.0, 0.1, 13.89, 1.5)
    assert v[0] == 10.0 and s[0] == 10.0
    assert np.allclose(v[1:], np.minimum(10.0 + 0.15 * np.arange(1, len(v)), 13.89))
    assert np.allclose(np.diff(s), v[1:] * 0.1)
    assert s[-1] > 60.0 >= s[-2]  # ends on the step that leaves the route


def test_hold_keeps_the_speed_until_the_given_position():
    v, s = play_forward(0.0, 8.0, 20.0, 50.0, 0.1, 13.89, 1.5)
    held = s[:-1] < 20.0
    assert np.all(v[1:][held] == 8.0) and v[-1] > 8.0


def test_slow_profiles_are_driven_exactly_and_hold_until_their_ramp():
    hold, ramp = np.array([4.0, 8.0, 12.0, 13.89]), np.array([40.0, 50.0, 30.0, 5.0])
    v, s = slow_profiles(5.0, 10.0, hold, ramp, 120.0, 0.1, 13.89, 1.5)
    assert np.all(np.abs(np.diff(v, axis=1)) <= 0.15 + 1e-9) and v.min() >= 0 and v.max() <= 13.89 + 1e-9
    assert np.allclose(np.diff(s, axis=1), v[:, 1:] * 0.1)  # the simulator's integration
    assert np.all(s[:, -1] > 120.0)  # every row runs until it has left the route
    for row, (w, at) in enumerate(zip(hold, ramp)):
        changed = np.argmax(v[row] == w) if w != 10.0 else 0
        before = (np.arange(v.shape[1]) > changed) & (s[row] < at)
        assert np.all(v[row][np.r_[False, before[:-1]]] == w)  # held until the front passes the ramp start
        assert v[row, -1] == 13.89  # and then up to v_max


def test_stop_and_go_stands_before_its_stop_and_leaves_from_rest():
    v, s, stand = stop_and_go(10.0, 10.0, 60.0, 120.0, 0.1, 13.89, 1.5)
    assert v[stand] == 0 and s[stand] <= 60.0 and 60.0 - s[stand] < 10.0 * 0.1 + 1e-9
    assert np.all(np.abs(np.diff(v)) <= 0.15 + 1e-9) and np.allclose(np.diff(s), v[1:] * 0.1)
    assert v[stand + 1] == pytest.approx(0.15) and s[-1] > 120.0
    assert stop_and_go(40.0, 10.0, 60.0, 120.0, 0.1, 13.89, 1.5) is None  # 33 m of braking, 20 m left
    v, s, stand = stop_and_go(30.0, 0.0, 60.0, 120.0, 0.1, 13.89, 1.5)  # one standing waits where it is
    assert stand == 0 and s[0] == 30.0 and v[1] == pytest.approx(0.15)
    # all but stopped (the simulator reports 4e-10 m/s): it stands where it is at once, as if stopped,
    # rather than creeping on for as long as the route takes at a braking step's speed (1,333 s)
    v, s, stand = stop_and_go(30.0, 4e-10, 60.0, 120.0, 0.1, 13.89, 1.5)
    assert stand == 1 and s[stand] - 30.0 < 1e-9 and v[stand + 1] == pytest.approx(0.15) and len(v) < 200


def test_windows_of_many_plans_are_each_plans_own():
    cover = RouteCoverage(np.array([3, 4, 5, 9]), np.array([20.0, 40.0, 60.0, 95.0]), np.array([30.0, 55.0, 80.0, 110.0]),
                          20.0, 110.0)
    hold, ramp = np.array([4.0, 8.0, 12.0]), np.array([40.0, 50.0, 30.0])
    v, s = slow_profiles(45.0, 10.0, hold, ramp, 120.0, 0.1, 13.89, 1.5)
    plans = [Plan(7, v[r], s[r]) for r in range(len(v))]
    buffers = np.linspace(0.0, 2.5, 10)
    tiles, first, last = plans_windows(plans, cover, buffers)
    assert tiles.tolist() == [4, 5, 9]  # the tile left behind (its stretch ends before 45 m) is dropped
    for r, plan in enumerate(plans):  # per plan: the steps its front enters and leaves each stretch, padded
        k = np.arange(len(plan.pos_m), dtype=float)
        k_in, k_out = np.interp(cover.s_in_m[1:], plan.pos_m, k), np.interp(cover.s_out_m[1:], plan.pos_m, k)
        assert first[r].tolist() == (7 + np.maximum(np.floor(k_in - buffers[tiles]), 0)).astype(int).tolist()
        assert last[r].tolist() == (7 + np.ceil(k_out + buffers[tiles])).astype(int).tolist()


def test_the_offer_grid_is_made_once_per_setting_and_not_to_be_changed():
    holds, arrivals = offer_grid(13.89, 1.0, [1.0, 0.5])
    assert offer_grid(13.89, 1.0, (1.0, 0.5))[0] is holds and np.all(arrivals > holds)
    with pytest.raises(ValueError):
        holds[0] = 0.0


def test_free_shifts_finds_the_first_time_a_set_of_cells_is_free():
    table = ReservationTable(n_tiles=3)
    table.reserve(np.arange(10, 20), np.full(10, 1), vehicle=0)
    steps, tiles = np.array([5, 6, 7]), np.array([1, 1, 2])
    free = table.free_shifts(steps, tiles, np.arange(20))
    assert free.tolist() == [True] * 4 + [False] * 11 + [True] * 5  # shifts 4..14 put a tile-1 cell on 10..19


def test_reservation_conflicts_only_where_cells_meet():
    cover = RouteCoverage(np.array([3, 4]), np.array([10.0, 12.0]), np.array([12.0, 14.0]), 10.0, 14.0)
    plan = Plan(100, np.full(41, 10.0), 0.0 + np.arange(41) * 1.0)  # 10 m/s, 1 m per step
    steps, tiles = tile_cells(plan, cover, np.zeros(5) + 1.0)
    assert set(tiles.tolist()) == {3, 4}
    assert steps[tiles == 3].min() == 109 and steps[tiles == 3].max() == 113  # s 10..12, +-1 step
    table = ReservationTable(n_tiles=5)
    assert table.is_free(steps, tiles)
    table.reserve(steps, tiles, vehicle=0)
    assert not table.is_free(np.array([111]), np.array([3]))
    assert table.is_free(np.array([111]), np.array([2]))
    assert table.is_free(np.array([5000]), np.array([3]))  # the table grows on demand


def test_plans_on_a_shared_lane_must_keep_their_spacing():
    lead = Plan(0, np.full(50, 10.0), 20.0 + np.arange(50) * 1.0)
    close = Plan(0, np.full(50, 10.0), 16.0 + np.arange(50) * 1.0)
    far = Plan(0, np.full(50, 10.0), 10.0 + np.arange(50) * 1.0)
    assert not keeps_distance(close, lead, 0.0, 0.0, -np.inf, 6.0)
    assert keeps_distance(far, lead, 0.0, 0.0, -np.inf, 6.0)


def test_bad_aim_values_are_refused():
    with pytest.raises(ConfigError, match="aim.tile_m"):
        AimConfig(tile_m=0)
    with pytest.raises(ConfigError, match="aim.approach_decel_mps2"):
        AimConfig(approach_decel_mps2=-1.0)
    with pytest.raises(ConfigError, match="aim.arrival_speed_fractions"):
        AimConfig(arrival_speed_fractions=(1.0, 1.2))
    with pytest.raises(ConfigError, match="aim.offer_speed_step_mps"):
        AimConfig(offer_speed_step_mps=0.0)


def test_the_paper_preset_keeps_the_buffers_and_drops_the_offers():
    paper = AimConfig(static_buffer_m=0.5, time_buffer_edge_s=0.3).fcfs()
    assert not paper.offers and paper.retry_interval_s == 0.5
    assert paper.static_buffer_m == 0.5 and paper.time_buffer_edge_s == 0.3


@pytest.mark.sumo
@pytest.mark.parametrize("controller,vehicles", [("aim", 3), ("aim", 5), ("aim", 8), ("aim", 12), ("aim-fcfs", 5),
                                                 ("aim-fcfs", 12), ("aim-replan", 3), ("aim-replan", 5),
                                                 ("aim-replan", 8)])
@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_aim_is_collision_free_and_never_stuck(network, vehicles, controller, sumo_pool):
    job = SimulateJob(controller=controller, scenarios=60, seed=11, env=EnvConfig(network=network),
                      scenario=ScenarioConfig(n_vehicles=vehicles))
    episodes, _ = simulate(job, progress=False, pool=sumo_pool)
    assert episodes["collision"].sum() == 0
    assert not episodes["stuck"].any() and (episodes["vehicles_left"] == vehicles).all()
    assert episodes["max_abs_accel_mps2"].max() <= 1.5 + 1e-9
    assert episodes["mean_delay_s"].mean() > 0  # it does make vehicles wait


@pytest.mark.sumo
def test_replanning_aim_acts_on_the_state_alone():
    # A fresh manager shown any one observation of an episode commands what the one that drove the
    # whole episode commanded there; the paper's AIM, which remembers its grants, does not.
    from aim.manager import AimController, AimReplanController
    from sumo_bridge.env import IntersectionEnv
    from sumo_bridge.episode import run_episode
    from sumo_bridge.scenarios import make_scenario

    env = IntersectionEnv(EnvConfig(), "priority")
    differs = {}
    for kind in (AimReplanController, AimController):
        differs[kind.name] = 0
        for index in range(4):
            record = run_episode(env, kind(), make_scenario("four_way", ScenarioConfig(), "test", 3, index))
            fresh = kind()
            for t, obs in enumerate(record.observations[:-1]):
                fresh.reset(env.context)
                driving = obs.status == 1
                differs[kind.name] += int(not np.allclose(fresh.act(obs)[driving], record.actions_mps2[t][driving]))
    assert differs["aim-replan"] == 0
    assert differs["aim"] > 0


@pytest.mark.sumo
@pytest.mark.parametrize("controller", ["aim-fcfs", "aim-replan"])
def test_a_gentler_approach_brakes_gently_and_stays_collision_free(controller):
    # With approach_decel_mps2 half the limit, most braking is gentle (the paper's AIM brakes at the
    # limit), and the manager still lets everyone through without a collision. (`aim` itself rarely has
    # a vehicle without a plan: its offers brake early, at the limit, from the request on.)
    from aim.manager import AimFcfsController, AimReplanController
    from sumo_bridge.env import IntersectionEnv
    from sumo_bridge.episode import run_episode
    from sumo_bridge.scenarios import make_scenario

    env = IntersectionEnv(EnvConfig(), "priority")
    hard_share = {}
    for decel in (0.0, 0.75):
        kind = {"aim-fcfs": AimFcfsController, "aim-replan": AimReplanController}[controller]
        manager = kind(AimConfig(approach_decel_mps2=decel))
        braking = []
        for index in range(20):
            record = run_episode(env, manager, make_scenario("four_way", ScenarioConfig(), "test", 5, index))
            assert not record.metrics["collision"] and not record.metrics["stuck"]
            driving = np.array([o.status_codes for o in record.observations[:-1]]) == 1
            accel = record.actions_mps2[driving]
            braking.append(accel[accel < -0.1])
        braking = np.concatenate(braking)
        assert braking.size > 50
        hard_share[decel] = float((braking < -1.0).mean())
    assert hard_share[0.0] > 0.8
    assert hard_share[0.75] < 0.5 * hard_share[0.0]


@pytest.mark.sumo
@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_offers_bring_aim_within_15_percent_of_the_optimal_schedule(network, sumo_pool):
    # The same scenarios under the optimal schedule, AIM with offers and the paper's AIM: offers answer
    # a refusal with a later arrival, so fewer vehicles stop and episodes end sooner.
    rows = {}
    for controller in ("optimal", "aim", "aim-fcfs"):
        job = SimulateJob(controller=controller, scenarios=60, seed=4, env=EnvConfig(network=network))
        episodes, _ = simulate(job, progress=False, pool=sumo_pool)
        assert episodes["collision"].sum() == 0
        rows[controller] = episodes
    ratio = rows["aim"]["length_s"].mean() / rows["optimal"]["length_s"].mean()
    assert ratio <= 1.15
    assert rows["aim"]["length_s"].mean() < rows["aim-fcfs"]["length_s"].mean()
    assert rows["aim"]["stopped_share"].mean() < rows["aim-fcfs"]["stopped_share"].mean()
    assert 0 < rows["aim-fcfs"]["stopped_share"].mean() <= 1
