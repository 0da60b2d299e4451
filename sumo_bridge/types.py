"""Plain data shared by the simulator, the controllers and the experiments."""
from __future__ import annotations

from dataclasses import dataclass
from itertools import chain
from typing import Protocol

import numpy as np

from sumo_bridge.routes import RoutePath
from sumo_bridge.scenarios import Scenario

WAITING, DRIVING, LEFT = 0, 1, 2
"""Vehicle status: not yet entered, in the network, left the network."""

STATE_COLUMNS = ("x_m", "y_m", "speed_mps", "heading_rad", "x_dest_m", "y_dest_m")
"""Per-vehicle state, the paper's (x, y, v, psi, x_dest, y_dest); heading counter-clockwise from east."""


class Observation:
    """Full state of an episode after a step; vehicle i of the scenario is row i.

    A waiting vehicle's row holds its entry point and entry heading at speed 0; a vehicle that has left
    keeps the route's end point and final heading at speed 0. `status` tells them apart.
    The step builds plain tuples; the numpy views are made only when first asked for, since most
    steps of most controllers need only a few of them. Slots only: one is made every step.
    """

    __slots__ = ("time_s", "x", "y", "speed", "angle", "dest", "route_pos", "status_codes", "reward", "human",
                 "_arrays")

    def __init__(self, time_s: float, x: tuple, y: tuple, speed: tuple, angle: tuple, dest: tuple,
                 route_pos: tuple, status_codes: tuple, reward: float = 0.0, human: tuple | None = None) -> None:
        self.time_s = time_s
        """Episode time: 0 when the first vehicle enters [s]."""
        # Flat tuples of floats: the garbage collector stops tracking those, and an episode keeps
        # hundreds of observations alive.
        self.x, self.y, self.speed, self.angle, self.dest = x, y, speed, angle, dest
        self.route_pos, self.status_codes = route_pos, status_codes
        self.reward = reward
        """Reward of the step that led here (0 at the start of an episode)."""
        self.human = human if human is not None else (False,) * len(status_codes)
        """Per vehicle: human-driven (SUMO moves it; a command to it is ignored). One tuple per episode."""
        self._arrays: dict[str, np.ndarray] | None = None

    def _cached(self, name: str, make) -> np.ndarray:
        if self._arrays is None:
            self._arrays = {}
        if name not in self._arrays:
            self._arrays[name] = make()
        return self._arrays[name]

    def _make_state(self) -> np.ndarray:
        return stacked_states((self,))[0]

    @property
    def state(self) -> np.ndarray:
        """(n, 6) per STATE_COLUMNS."""
        return self._cached("state", self._make_state)

    @property
    def status(self) -> np.ndarray:
        """(n,) WAITING, DRIVING or LEFT."""
        return self._cached("status", lambda: np.array(self.status_codes, dtype=np.int8))

    @property
    def speed_mps(self) -> np.ndarray:
        return self._cached("speed", lambda: np.array(self.speed, dtype=float))

    @property
    def route_pos_m(self) -> np.ndarray:
        """(n,) front bumper's distance along its route [m]."""
        return self._cached("route_pos", lambda: np.array(self.route_pos, dtype=float))

    @property
    def angle_deg(self) -> np.ndarray:
        """(n,) SUMO's angle, degrees clockwise from north."""
        return self._cached("angle", lambda: np.array(self.angle, dtype=float))


def columns(observations: tuple[Observation, ...] | list[Observation], name: str, dtype=float) -> np.ndarray:
    """(T, n) one per-vehicle field (`speed`, `status_codes`, ...) of many observations of n vehicles, read
    through one flat iterator: a third of the time of numpy's conversion of the nested tuples."""
    n = len(observations[0].status_codes) if observations else 0
    flat = np.fromiter(chain.from_iterable([getattr(o, name) for o in observations]), dtype, len(observations) * n)
    return flat.reshape(len(observations), n)


def stacked_states(observations: tuple[Observation, ...] | list[Observation]) -> np.ndarray:
    """States of many observations of n vehicles at once (an episode's, or one per episode of a batch),
    (T, n, 6) per STATE_COLUMNS: far cheaper than stacking `o.state` one by one."""
    x, y, speed = (columns(observations, name) for name in ("x", "y", "speed"))
    angle = np.radians(columns(observations, "angle"))
    dest = np.array([o.dest for o in observations], dtype=float).reshape(x.shape + (2,))
    heading = np.arctan2(np.cos(angle), np.sin(angle))
    return np.concatenate([np.stack([x, y, speed, heading], axis=-1), dest], axis=-1)


@dataclass(frozen=True)
class EpisodeContext:
    """What a controller may know of an episode before it starts."""

    scenario: Scenario
    routes: tuple[RoutePath, ...]
    """Route of each vehicle, in scenario order."""
    network_routes: tuple[RoutePath, ...]
    """Every route of the network, whether or not this scenario uses it."""
    dt_s: float
    v_max_mps: float
    accel_limit_mps2: float
    vehicle_length_m: float
    vehicle_width_m: float
    entry_pos_m: float
    """Route position of a vehicle's front bumper when it enters [m]."""
    continuous: bool = False
    """Continuous flow: vehicles enter when the area has room, not at their scenario times."""
    speed_noise: float = 0.0
    """Bound u_max of the velocity noise: executed speed = commanded x (1 + u), |u| <= u_max."""
    entry_gate_m: float = 0.0
    """Continuous flow: a vehicle enters an arm only once the one let in before it is beyond this route
    position [m]."""
    admit_until_s: float = 0.0
    """Continuous flow: vehicles not let in by this time never enter (0: no limit) [s]."""
    held_on_entry: tuple[bool, ...] = ()
    """Per vehicle: the env lets it in, however late, only once it could stop a car length and
    `hold_gap_m` behind the vehicle ahead braking at its hardest (`EnvConfig.hold_behind_humans`: a
    commanded vehicle due on an arm after a human driver; continuous flow's entrants, held by the same test
    under `hold_in_flow`, are left to the coordinators' own model of its gate); empty: none is."""
    hold_gap_m: float = 0.0
    """The gap of `held_on_entry`'s test, beyond a car length [m]."""

    def entry_closed(self, time_s: float) -> bool:
        """Whether the vehicles still waiting at `time_s` will never enter: past `admit_until_s`, with a
        step to spare. Whoever plans room for them, or keeps out of their way, can stop doing so."""
        return self.admit_until_s > 0 and time_s > self.admit_until_s + self.dt_s


class Controller(Protocol):
    """State in, accelerations out. `drives` is False for SUMO's own right-of-way baselines.

    A controller may also say, as class attributes, what the experiments would otherwise infer from
    its name (absent, each has the default in brackets): `needs_model` (built from a trained model
    folder) [False], `batched` (many episodes per forward pass) [False], `max_vehicles` [any],
    `continuous` (handles continuous flow) [True], `labels_any_state` (its command is a function of the
    state alone, so it can label states it did not drive to) [False], `reference` (compared with the
    trained model scenario by scenario in Table II) [False], `config_section` (the experiment file's
    section its constructor takes, e.g. 'aim') [None]."""

    name: str
    drives: bool
    junction_type: str
    """Junction type of the net the controller runs on."""

    def reset(self, context: EpisodeContext) -> None: ...

    def act(self, obs: Observation) -> np.ndarray:
        """Accelerations (n,) [m/s^2] for every vehicle; entries of non-driving vehicles are ignored."""
        ...
