"""Seeded scenarios: who enters on which arm, when, and bound for which arm.

Scenario `index` of seed `seed` in stream `stream` is always the same scenario: it is drawn from its
own generator, `SeedSequence([stream tag, seed, index])`. The training and test streams have different
tags, so their generators never coincide. Which vehicles are human-driven is drawn from a generator of
its own, so that a human share leaves the arms, times and destinations as they are, and the mix of a
larger share contains that of a smaller one.
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from networks import NETWORKS
from sumo_bridge.errors import ConfigError

MAX_VEHICLES = 12
STREAM_TAGS: dict[str, int] = {"train": 0x7A41, "test": 0x7E57, "collision": 0xC011, "rollout": 0xDA66,
                             "validation": 0x7A1D}
"""Entropy word that keeps each stream's generators apart."""
HUMAN_TAG = 0x4D4E
"""Entropy word of the generator that picks the human-driven vehicles."""


@dataclass(frozen=True)
class ScenarioConfig:
    """How scenarios are drawn."""

    n_vehicles: int = 5
    """Vehicles per scenario (1..12)."""
    entry_window_s: float = 5.0
    """Entry times are drawn uniformly in [0, entry_window_s] [s] (before same-arm spacing)."""
    min_headway_s: float = 2.0
    """Least time between two entries on the same arm [s]."""
    entry_speed_mps: float = 10.0
    """Speed at which every vehicle enters at the start of its arm [m/s]."""
    time_step_s: float = 0.1
    """Entry times are multiples of this [s]; match the environment's step."""
    flow_s: float = 0.0
    """0: a single interaction of n_vehicles. Else continuous flow: vehicles keep arriving for this
    long [s] (n_vehicles is then unused; the env's max_in_area lets them in)."""
    flow_rate_vps: float = 0.5
    """Arrival rate of continuous flow, a Poisson process over all arms [vehicles/s]."""
    human_share: float = 0.0
    """Probability that a vehicle is human-driven: SUMO's driver model and the junction's right of way
    move it, and no controller can command it."""
    human_sigma: float = 0.0
    """Driver imperfection of the human-driven vehicles (SUMO's sigma; 0.5 is SUMO's default)."""

    def __post_init__(self) -> None:
        if self.flow_s < 0 or self.flow_rate_vps <= 0:
            raise ConfigError(f"flow_s must be >= 0 and flow_rate_vps > 0, got {self.flow_s}, {self.flow_rate_vps}")
        if not 1 <= self.n_vehicles <= MAX_VEHICLES:
            raise ConfigError(f"vehicles must be between 1 and {MAX_VEHICLES}, got {self.n_vehicles}")
        for name in ("entry_window_s", "min_headway_s", "entry_speed_mps"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.time_step_s <= 0:
            raise ConfigError(f"time_step_s must be > 0, got {self.time_step_s}")
        for name in ("human_share", "human_sigma"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of a scenario."""

    entry_time_s: float
    origin: str
    destination: str
    entry_speed_mps: float
    human: bool = False
    """Driven by SUMO's driver model, not commanded."""


@dataclass(frozen=True)
class Scenario:
    """Vehicles sorted by entry time; the first enters at 0 s."""

    network: str
    vehicles: tuple[VehicleSpec, ...]
    stream: str = "test"
    seed: int = 0
    index: int = 0
    human_sigma: float = 0.0
    """Driver imperfection of its human-driven vehicles."""

    @property
    def has_humans(self) -> bool:
        return any(v.human for v in self.vehicles)


def check_network(network: str) -> None:
    if network not in NETWORKS:
        raise ConfigError(f"unknown network '{network}' (known: {', '.join(sorted(NETWORKS))})")


def entry_combinations(network: str, n_vehicles: int) -> list[tuple[str, ...]]:
    """Every assignment of entry arms to n vehicles (4**5 = 1,024 for five on the 4-way)."""
    check_network(network)
    return list(itertools.product(NETWORKS[network].arms, repeat=n_vehicles))


def scenario_rng(stream: str, seed: int, index: int) -> np.random.Generator:
    """The generator of scenario `index` of `seed` in `stream`: 'train' (the expert data), 'collision'
    (candidates for the collision data), 'rollout' (the model's own, labelled: DAgger), 'validation'
    (choosing among a run's models) or 'test' (evaluation)."""
    if stream not in STREAM_TAGS:
        raise ConfigError(f"unknown scenario stream '{stream}' (known: {', '.join(STREAM_TAGS)})")
    if seed < 0 or index < 0:
        raise ConfigError(f"seed and index must be >= 0, got seed={seed}, index={index}")
    return np.random.default_rng(np.random.SeedSequence([STREAM_TAGS[stream], seed, index]))


def _entry_times(origins: tuple[str, ...], cfg: ScenarioConfig, rng: np.random.Generator) -> np.ndarray:
    steps = np.round(rng.uniform(0.0, cfg.entry_window_s, size=len(origins)) / cfg.time_step_s)
    headway = int(np.ceil(cfg.min_headway_s / cfg.time_step_s - 1e-9))
    for arm in set(origins):
        idx = [i for i, o in enumerate(origins) if o == arm]
        idx.sort(key=lambda i: steps[i])
        for prev, cur in zip(idx, idx[1:]):
            steps[cur] = max(steps[cur], steps[prev] + headway)
    return (steps - steps.min()) * cfg.time_step_s


def sample_scenario(network: str, cfg: ScenarioConfig, rng: np.random.Generator,
                    origins: tuple[str, ...] | None = None) -> Scenario:
    """Draw one scenario; `origins` fixes the entry arms (one entry combination), else they are drawn."""
    check_network(network)
    arms = NETWORKS[network].arms
    if origins is None:
        origins = tuple(arms[k] for k in rng.integers(len(arms), size=cfg.n_vehicles))
    elif len(origins) != cfg.n_vehicles or any(o not in arms for o in origins):
        raise ConfigError(f"origins {origins} do not fit {cfg.n_vehicles} vehicles on {network}")
    dests = tuple(str(rng.choice([a for a in arms if a != o])) for o in origins)
    times = _entry_times(origins, cfg, rng)
    order = np.lexsort((np.arange(len(times)), times))
    vehicles = tuple(VehicleSpec(round(float(times[k]), 6), origins[k], dests[k], cfg.entry_speed_mps)
                     for k in order)
    return Scenario(network, vehicles)


def sample_flow(network: str, cfg: ScenarioConfig, rng: np.random.Generator) -> Scenario:
    """Continuous flow: Poisson arrivals for cfg.flow_s seconds, each on a random arm to another arm."""
    check_network(network)
    arms = NETWORKS[network].arms
    times, t = [], 0.0
    while True:
        t += rng.exponential(1.0 / cfg.flow_rate_vps)
        if t > cfg.flow_s:
            break
        times.append(round(round(t / cfg.time_step_s) * cfg.time_step_s, 6))
    vehicles = []
    for k, entry in enumerate(times):
        origin = str(arms[rng.integers(len(arms))])
        dest = str(rng.choice([a for a in arms if a != origin]))
        vehicles.append(VehicleSpec(entry - times[0], origin, dest, cfg.entry_speed_mps))
    return Scenario(network, tuple(vehicles))


def make_scenario(network: str, cfg: ScenarioConfig, stream: str, seed: int, index: int,
                  per_combination: bool = False) -> Scenario:
    """Scenario `index` of `seed`; with `per_combination`, index i uses entry combination i mod 4**n."""
    rng = scenario_rng(stream, seed, index)
    if cfg.flow_s > 0:
        s = sample_flow(network, cfg, rng)
    else:
        origins = None
        if per_combination:
            arms = NETWORKS[network].arms
            k = index % len(arms) ** cfg.n_vehicles
            origins = tuple(arms[(k // len(arms) ** p) % len(arms)] for p in reversed(range(cfg.n_vehicles)))
        s = sample_scenario(network, cfg, rng, origins)
    return Scenario(s.network, _with_humans(s.vehicles, cfg, stream, seed, index), stream, seed, index,
                    cfg.human_sigma if cfg.human_share > 0 else 0.0)


def _with_humans(vehicles: tuple[VehicleSpec, ...], cfg: ScenarioConfig, stream: str, seed: int,
                 index: int) -> tuple[VehicleSpec, ...]:
    """Vehicle i is human-driven if draw i of the scenario's own human generator is below the share."""
    if cfg.human_share <= 0:
        return vehicles
    rng = np.random.default_rng(np.random.SeedSequence([HUMAN_TAG, STREAM_TAGS[stream], seed, index]))
    draws = rng.uniform(size=len(vehicles))
    return tuple(dataclasses.replace(v, human=bool(u < cfg.human_share)) for v, u in zip(vehicles, draws))
