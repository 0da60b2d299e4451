"""Plain data shared by the simulator, the controllers and the experiments."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sumo_bridge.routes import RoutePath
from sumo_bridge.scenarios import Scenario

WAITING, DRIVING, LEFT = 0, 1, 2
"""Vehicle status: not yet entered, in the network, left the network."""

STATE_COLUMNS = ("x_m", "y_m", "speed_mps", "heading_rad", "x_dest_m", "y_dest_m")
"""Per-vehicle state, the paper's (x, y, v, psi, x_dest, y_dest); heading counter-clockwise from east."""


@dataclass(frozen=True)
class Observation:
    """Full state of an episode after a step; row i is vehicle i of the scenario.

    A waiting vehicle's row holds its entry point and entry heading at speed 0; a vehicle that has left
    keeps the route's end point and final heading at speed 0. `status` tells them apart.
    """

    time_s: float
    """Episode time: 0 when the first vehicle enters [s]."""
    state: np.ndarray
    """(n, 6) per STATE_COLUMNS."""
    status: np.ndarray
    """(n,) WAITING, DRIVING or LEFT."""
    route_pos_m: np.ndarray
    """(n,) front bumper's distance along its route [m]."""
    angle_deg: np.ndarray
    """(n,) SUMO's angle, degrees clockwise from north."""

    @property
    def speed_mps(self) -> np.ndarray:
        return self.state[:, 2]


@dataclass(frozen=True)
class EpisodeContext:
    """What a controller may know of an episode before it starts."""

    scenario: Scenario
    routes: tuple[RoutePath, ...]
    """Route of each vehicle, in scenario order."""
    dt_s: float
    v_max_mps: float
    accel_limit_mps2: float
    vehicle_length_m: float
    vehicle_width_m: float


class Controller(Protocol):
    """State in, accelerations out. `drives` is False for SUMO's own right-of-way baselines."""

    name: str
    drives: bool
    junction_type: str
    """Junction type of the net the controller runs on."""

    def reset(self, context: EpisodeContext) -> None: ...

    def act(self, obs: Observation) -> np.ndarray:
        """Accelerations (n,) [m/s^2] for every vehicle; entries of non-driving vehicles are ignored."""
        ...
