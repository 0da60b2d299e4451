"""Errors a user can cause; the CLI turns each into one line on stderr and a non-zero exit."""
from __future__ import annotations


class IntersectError(Exception):
    """Base class of every error the suite reports to a user as one line."""


class ConfigError(IntersectError):
    """A name, value or file given by the user is not acceptable."""


class NetworkError(IntersectError):
    """A network is unknown, its sources are missing, or netconvert failed."""


class SumoStartError(IntersectError):
    """SUMO refused to start or to load a network."""


class InsertionError(IntersectError):
    """SUMO did not insert a vehicle at the time the scenario asks for."""


class SimulationError(IntersectError):
    """A simulation could not be completed (a worker process died, a dataset is inconsistent)."""
