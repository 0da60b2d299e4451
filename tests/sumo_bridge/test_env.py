"""Reward, metrics and episode ends, against real SUMO."""
from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sumo_bridge.controllers import Uncoordinated
from sumo_bridge.env import EnvConfig, _truncation_step, check_scenario
from sumo_bridge.episode import run_episode
from sumo_bridge.gym_env import IntersectionGymEnv
from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import Scenario, ScenarioConfig, VehicleSpec
from sumo_bridge.types import DRIVING
from tests.aim.test_safety import AlwaysBrake

pytestmark = pytest.mark.sumo


def test_lone_vehicle_return_is_the_speed_reward_and_it_has_no_delay(make_env):
    env = make_env()
    rec = run_episode(env, Uncoordinated(), Scenario("four_way", (VehicleSpec(0.0, "E", "N", 10.0),)))
    speeds = [o.speed_mps[0] for o in rec.observations[1:] if o.status[0] == DRIVING]
    assert rec.metrics["return"] == pytest.approx(sum(speeds) / 13.89)
    assert rec.metrics["mean_delay_s"] == 0.0
    assert rec.metrics["length_s"] == pytest.approx(0.1 * len(rec.rewards))
    assert not rec.metrics["collision"] and not rec.metrics["stuck"]


def test_collision_penalty_is_charged_once_per_vehicle_when_the_episode_goes_on(make_env):
    env = make_env(end_on_collision=False)
    scenario = Scenario("four_way", (VehicleSpec(0.0, "N", "S", 10.0), VehicleSpec(0.0, "W", "E", 10.0)))
    rec = run_episode(env, Uncoordinated(), scenario)
    speed_part = sum(o.speed_mps[o.status == DRIVING].sum() / 13.89 for o in rec.observations[1:])
    assert rec.metrics["collision"] and rec.metrics["vehicles_left"] == 2
    assert rec.metrics["return"] == pytest.approx(speed_part - 2 * 100.0)


def test_time_limit_truncates_and_marks_stuck(make_env):
    env = make_env(max_episode_s=3.0)
    rec = run_episode(env, Uncoordinated(), Scenario("four_way", (VehicleSpec(0.0, "N", "S", 10.0),)))
    assert rec.metrics["stuck"] and rec.metrics["length_s"] == pytest.approx(3.0)


def test_gymnasium_env_passes_the_checker_and_plays_an_episode():
    env = IntersectionGymEnv()
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=5)
    assert obs.shape == (5, 7)
    done, steps = False, 0
    while not done:
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        done, steps = terminated or truncated, steps + 1
    assert steps > 10
    env.close()


def test_stacked_states_follow_the_state_definition_across_episodes(make_env):
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario
    from sumo_bridge.types import stacked_states

    env = make_env()
    records = [run_episode(env, Uncoordinated(), make_scenario("four_way", ScenarioConfig(), "test", 0, i))
               for i in (2, 3)]
    # a batch of observations from two episodes (other destinations), as a batched policy sees them
    batch = [o for pair in zip(records[0].observations[::7], records[1].observations[::7]) for o in pair]
    states = stacked_states(batch)
    assert states.shape == (len(batch), 5, 6)
    for o, s in zip(batch, states):
        assert np.array_equal(s[:, :3], np.column_stack([o.x, o.y, o.speed]))
        assert np.array_equal(s[:, 4:], np.array(o.dest))
        heading = np.radians(90.0 - np.array(o.angle))  # SUMO: clockwise from north; ours: anti-clockwise from east
        assert np.allclose(np.cos(s[:, 3]), np.cos(heading)) and np.allclose(np.sin(s[:, 3]), np.sin(heading))
        assert np.array_equal(s, o.state)
    assert not np.array_equal(states[0, :, 4:], states[1, :, 4:])


def test_continuous_flow_keeps_the_area_under_its_cap_and_spaces_each_arm(make_env):
    from aim.manager import AimController
    from sumo_bridge.scenarios import ScenarioConfig, make_scenario
    from sumo_bridge.types import LEFT, WAITING

    env = make_env(max_in_area=5, admit_until_s=90.0, max_episode_s=250.0)
    scenario = make_scenario("four_way", ScenarioConfig(flow_s=90.0, flow_rate_vps=0.5), "test", 0, 2)
    assert len(scenario.vehicles) > 30  # more arrivals than the area can serve in the time
    rec = run_episode(env, AimController(), scenario)
    status = np.array([o.status_codes for o in rec.observations])
    assert (status == DRIVING).sum(axis=1).max() == 5  # the cap binds and holds
    entered = np.flatnonzero((status != WAITING).any(axis=0))
    first = [int(np.argmax(status[:, i] != WAITING)) for i in entered]
    assert first == sorted(first)  # let in in scenario order
    assert all(round(scenario.vehicles[i].entry_time_s / 0.1) <= f for i, f in zip(entered, first))
    assert max(first) * 0.1 <= 90.0 + 1e-9 and len(entered) < len(scenario.vehicles)  # the rest never enter
    assert rec.metrics["vehicles_entered"] == len(entered) == rec.metrics["vehicles_left"]
    assert not rec.metrics["collision"] and not rec.metrics["stuck"]
    assert (status[-1, entered] == LEFT).all()


def test_gymnasium_env_refuses_a_non_finite_action():
    env = IntersectionGymEnv()
    env.reset(seed=1)
    for bad in ([np.nan, 0, 0, 0, 0], [np.inf, 0, 0, 0, 0], [0.0, 0.0]):
        with pytest.raises(ValueError, match="finite accelerations"):
            env.step(np.array(bad))
    env.close()


def test_a_second_gymnasium_env_in_one_process_names_the_way_out():
    first = IntersectionGymEnv()
    first.reset(seed=1)
    second = IntersectionGymEnv(EnvConfig(network="three_way"))
    with pytest.raises(RuntimeError, match="AsyncVectorEnv"):
        first.step(np.zeros(5))
    second.reset(seed=2)
    second.close()


def test_an_async_vector_env_runs_two_intersections_side_by_side():
    from functools import partial

    import gymnasium as gym

    from sumo_bridge.gym_env import ENV_ID

    # "module:id" imports the module that registers the id in each new process
    envs = gym.vector.AsyncVectorEnv([partial(gym.make, f"sumo_bridge.gym_env:{ENV_ID}")] * 2, context="spawn")
    try:
        obs, _ = envs.reset(seed=[3, 4])
        assert obs.shape == (2, 5, 7) and not np.array_equal(obs[0], obs[1])
        for _ in range(20):
            obs, reward, terminated, truncated, _ = envs.step(np.zeros((2, 5), np.float32))
        assert np.isfinite(reward).all() and obs.shape == (2, 5, 7)
    finally:
        envs.close()


@pytest.mark.parametrize("hold", [True, False])
def test_in_continuous_flow_a_vehicle_enters_only_once_it_could_stop_behind_the_one_ahead(make_env, hold):
    # three vehicles due on the east arm 1 s apart, each braked to a stop as soon as it enters: once the gate
    # lets the next one in at 10 m/s it has 5 m to the rear of one that is slowing to a stop
    env = make_env(max_in_area=5, admit_until_s=30.0, max_episode_s=40.0, end_on_collision=False, hold_in_flow=hold)
    scenario = Scenario("four_way", tuple(VehicleSpec(1.0 * k, "E", "W", 10.0) for k in range(3)))
    rec = run_episode(env, AlwaysBrake(), scenario)  # an arm's queue then ends near its entry
    if not hold:
        assert rec.metrics["collision"]
        return
    assert not rec.metrics["collision_sumo"] and not rec.metrics["collision_geometric"]
    # the first stops 33 m in, where the next, entering at 10 m/s, could not stop behind it: it waits
    assert rec.metrics["vehicles_entered"] == 1 and rec.metrics["stuck"]
    assert rec.observations[-1].route_pos[0] < env.cfg.entry_gate_m + 40.0


@pytest.mark.parametrize("scenario, refused", [
    (ScenarioConfig(), None),
    (ScenarioConfig(min_headway_s=0.6), None),  # 6.27 m by the next entry: a car length and the clearance
    (ScenarioConfig(min_headway_s=0.5), "too short for entry_speed_mps 10.0: .* at most 5.23 m.* at least 0.60 s"),
    (ScenarioConfig(entry_speed_mps=0.0, min_headway_s=3.0), None),
    (ScenarioConfig(entry_speed_mps=0.0), "at least 2.80 s"),
    (ScenarioConfig(entry_speed_mps=13.89, min_headway_s=0.0, n_vehicles=1), None),  # no arm to share
    (ScenarioConfig(min_headway_s=0.0, flow_s=60.0), None),  # continuous flow's gate makes the room
    (ScenarioConfig(entry_speed_mps=14.0), r"entry_speed_mps \(14.0\) must be at most env.v_max_mps \(13.89\)"),
])
def test_scenarios_whose_entries_leave_no_room_are_refused(scenario, refused):
    if refused is None:
        check_scenario(EnvConfig(), scenario)
    else:
        with pytest.raises(ConfigError, match=refused):
            check_scenario(EnvConfig(), scenario)


@pytest.mark.parametrize("dt_s", [0.1, 0.05, 0.2, 0.3, 1.0])
@pytest.mark.parametrize("max_s", [120.0, 60.0, 7.3, 0.1, 0.3])
def test_the_truncation_step_is_the_first_at_the_episode_limit(dt_s, max_s):
    k = _truncation_step(dt_s, max_s)
    assert k * dt_s >= max_s - 1e-9 and (k == 0 or (k - 1) * dt_s < max_s - 1e-9)
