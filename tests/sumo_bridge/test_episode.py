"""The episode summary's pieces on hand-made observations."""
from __future__ import annotations

import numpy as np

from sumo_bridge.episode import stopped_share
from sumo_bridge.types import DRIVING, LEFT, WAITING, Observation, columns, stacked_states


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


def test_columns_and_states_are_the_nested_tuples_read_as_arrays():
    rng = np.random.default_rng(2)
    obs = [Observation(0.1 * t, *(tuple(rng.normal(size=3).tolist()) for _ in range(4)),
                       tuple((float(a), float(b)) for a, b in rng.normal(size=(3, 2))), tuple(rng.normal(size=3).tolist()),
                       tuple(int(k) for k in rng.integers(0, 3, 3))) for t in range(7)]
    for name in ("x", "y", "speed", "angle", "route_pos"):
        got = columns(obs, name)
        assert got.dtype == np.float64 and np.array_equal(got, np.array([getattr(o, name) for o in obs]))
    status = columns(obs, "status_codes", np.int8)
    assert status.dtype == np.int8 and np.array_equal(status, np.array([o.status_codes for o in obs]))
    states = stacked_states(obs)
    assert states.shape == (7, 3, 6)
    assert np.array_equal(states[..., 4:], np.array([o.dest for o in obs]))
    heading = np.radians(90.0 - np.array([o.angle for o in obs]))
    assert np.allclose(np.cos(states[..., 3]), np.cos(heading)) and np.allclose(np.sin(states[..., 3]), np.sin(heading))
    assert columns([], "speed").shape == (0, 0)
