"""The step-by-step comparison of a learner with AIM on AIM's own runs (`intersect imitation`)."""
from __future__ import annotations

import numpy as np
import pytest

from aim.manager import AimController
from experiments.imitation import _onsets, compare
from sumo_bridge.controllers import Uncoordinated
from sumo_bridge.env import EnvConfig
from sumo_bridge.scenarios import ScenarioConfig

pytestmark = pytest.mark.sumo


def test_aim_imitates_itself_exactly_and_full_speed_never_brakes():
    same = compare(AimController(), AimController(), 6, EnvConfig(), ScenarioConfig())
    assert same.steps > 500 and same.brake_share > 0
    assert same.mae_mps2 == 0 and same.brake_recall == same.brake_precision == same.onset_recall == 1
    never = compare(AimController(), Uncoordinated(), 6, EnvConfig(), ScenarioConfig())
    assert never.steps == same.steps and never.mae_mps2 > 0.05
    assert never.brake_recall == 0 and never.onset_recall == 0 and np.isnan(never.brake_precision)


def test_an_onset_is_a_vehicles_first_braking_step_after_one_without():
    steps = [np.zeros((0, 3)),
             np.array([[0, 1.0, 0], [1, -1.0, 0]]),      # vehicle 1 brakes on its first step: an onset
             np.array([[0, -1.0, 0], [1, -1.0, 0]]),     # 0 starts, 1 continues
             np.array([[0, 0.0, 0], [1, -1.0, 0]]),
             np.array([[0, -1.5, 0]])]                   # 0 again after a step without braking
    pairs, onset = _onsets(steps)
    assert len(pairs) == 7
    assert onset.tolist() == [False, True, True, False, False, False, True]
