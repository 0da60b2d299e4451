from __future__ import annotations

import numpy as np
import pytest

from sumo_bridge.errors import ConfigError
from sumo_bridge.scenarios import ScenarioConfig, entry_combinations, make_scenario

CFG = ScenarioConfig()


def test_same_seed_same_scenario_and_indices_differ():
    assert make_scenario("four_way", CFG, "test", 7, 3) == make_scenario("four_way", CFG, "test", 7, 3)
    distinct = {make_scenario("four_way", CFG, "test", 7, i).vehicles for i in range(50)}
    assert len(distinct) == 50


def test_train_and_test_streams_do_not_overlap():
    train = {make_scenario("four_way", CFG, "train", 0, i).vehicles for i in range(500)}
    test = {make_scenario("four_way", CFG, "test", 0, i).vehicles for i in range(500)}
    assert not train & test


def test_entry_combinations_are_enumerated_and_sampled_per_combination():
    combos = entry_combinations("four_way", 5)
    assert len(combos) == 1024 and len(set(combos)) == 1024
    assert len(entry_combinations("three_way", 5)) == 243
    for i in (0, 1, 517, 1023, 1024 + 5):
        s = make_scenario("four_way", CFG, "train", 0, i, per_combination=True)
        assert sorted(v.origin for v in s.vehicles) == sorted(combos[i % 1024])


@pytest.mark.parametrize("network", ["four_way", "three_way"])
def test_scenarios_are_well_formed(network):
    for i in range(300):
        s = make_scenario(network, ScenarioConfig(n_vehicles=8), "test", 1, i)
        times = np.array([v.entry_time_s for v in s.vehicles])
        assert times[0] == 0.0 and np.all(np.diff(times) >= 0)
        assert np.allclose(times * 10, np.round(times * 10))
        assert all(v.origin != v.destination for v in s.vehicles)
        for arm in {v.origin for v in s.vehicles}:
            t = sorted(v.entry_time_s for v in s.vehicles if v.origin == arm)
            assert np.all(np.diff(t) >= CFG.min_headway_s - 1e-9)


@pytest.mark.parametrize("n", [0, 13, -1])
def test_vehicle_count_out_of_range_is_refused(n):
    with pytest.raises(ConfigError, match="vehicles must be between 1 and 12"):
        ScenarioConfig(n_vehicles=n)


def test_continuous_flow_scenarios_are_poisson_arrivals_over_the_window():
    from sumo_bridge.scenarios import make_scenario

    cfg = ScenarioConfig(flow_s=300.0, flow_rate_vps=0.5)
    counts = [len(make_scenario("four_way", cfg, "test", 0, i).vehicles) for i in range(20)]
    assert 130 < np.mean(counts) < 170  # 0.5 vehicles/s for 300 s
    s = make_scenario("four_way", cfg, "test", 0, 0)
    times = [v.entry_time_s for v in s.vehicles]
    assert times == sorted(times) and times[0] == 0.0 and times[-1] <= 300.0
    assert all(v.origin != v.destination for v in s.vehicles)


def test_human_drivers_are_drawn_apart_from_the_rest_and_nest_across_shares():
    plain = [make_scenario("four_way", CFG, "test", 2, i) for i in range(200)]
    flags = {}
    for share in (0.0, 0.2, 0.5, 1.0):
        mixed = [make_scenario("four_way", ScenarioConfig(human_share=share), "test", 2, i) for i in range(200)]
        # arms, times and destinations are those of the scenario without humans
        assert all([(v.origin, v.destination, v.entry_time_s) for v in m.vehicles]
                   == [(v.origin, v.destination, v.entry_time_s) for v in p.vehicles] for m, p in zip(mixed, plain))
        flags[share] = np.array([[v.human for v in m.vehicles] for m in mixed])
    assert not flags[0.0].any() and flags[1.0].all()
    assert 0.15 < flags[0.2].mean() < 0.25 and 0.45 < flags[0.5].mean() < 0.55
    assert not (flags[0.2] & ~flags[0.5]).any()  # a human at 0.2 is a human at 0.5
    assert make_scenario("four_way", ScenarioConfig(), "test", 2, 5) == plain[5]


@pytest.mark.parametrize("field", ["human_share", "human_sigma"])
def test_human_settings_outside_zero_one_are_refused(field):
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match=field):
            ScenarioConfig(**{field: bad})
