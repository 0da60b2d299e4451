"""The episode summary's pieces on hand-made observations."""
from __future__ import annotations

import numpy as np

from sumo_bridge.episode import stopped_share
from sumo_bridge.types import DRIVING, LEFT, WAITING, Observation


def _obs(t: float, speed: tuple, pos: tuple, status: tuple) -> Observation:
    zero = (0.0,) * len(speed)
    return Observation(t, zero, zero, speed, zero, zero, pos, status)


def test_stopped_share_counts_vehicles_that_stood_still_before_the_box():
    box = np.array([90.0, 90.0, 90.0, 90.0])
    steps = [
        _obs(0.0, (10.0, 10.0, 0.0, 0.0), (5.0, 5.0, 0.0, 0.0), (DRIVING, DRIVING, DRIVING, WAITING)),
        _obs(0.1, (0.05, 10.0, 0.0, 0.0), (88.0, 95.0, 0.0, 0.0), (DRIVING, DRIVING, DRIVING, WAITING)),
        _obs(0.2, (0.0, 0.0, 3.0, 0.0), (88.0, 200.0, 10.0, 0.0), (DRIVING, LEFT, DRIVING, WAITING)),
    ]
    # 0 stands before the box; 1 is only at 0 once it has left; 2 starts from rest on its arm; 3 never enters.
    assert stopped_share(tuple(steps), box) == 2 / 3
    assert stopped_share(tuple(steps[:1]), box) == 1 / 3
