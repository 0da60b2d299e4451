"""How closely a trained Decision Transformer imitates AIM on AIM's own trajectories.

AIM (or the dataset's expert, `aim-replan`) drives every episode; at every step the model is also
asked what it would do (its return-to-go falling by the observed rewards as in a rollout), and its
answer is compared with the expert's command for each vehicle that is driving. This separates how
well the model fits its expert (here) from what its own mistakes lead to in closed loop
(`intersect simulate --controller dt`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from aim.manager import AimConfig
from dt.policy import DTController
from experiments.registry import EXPERT, make_controller
from sumo_bridge.env import EnvConfig, IntersectionEnv
from sumo_bridge.episode import run_episode
from sumo_bridge.scenarios import ScenarioConfig, make_scenario
from sumo_bridge.types import DRIVING, Controller, EpisodeContext, Observation

BRAKE_MPS2 = -0.5
"""An acceleration below this counts as braking."""


class _Shadow:
    """The expert drives; the learner's answer to every observation is kept next to the expert's."""

    name, drives, junction_type = "aim+dt", True, "priority"

    def __init__(self, expert: Controller, learner: Controller) -> None:
        self.expert, self.learner = expert, learner
        self.pairs: list[np.ndarray] = []
        """Per step: (driving vehicles, 3) of vehicle index, AIM's and the model's acceleration."""

    def reset(self, context: EpisodeContext) -> None:
        self.expert.reset(context)
        self.learner.reset(context)
        self.pairs.append(np.zeros((0, 3)))

    def act(self, obs: Observation) -> np.ndarray:
        expert, model = self.expert.act(obs), self.learner.act(obs)
        driving = np.flatnonzero(obs.status == DRIVING)
        self.pairs.append(np.column_stack([driving, expert[driving], model[driving]]))
        return expert


@dataclass(frozen=True)
class ImitationReport:
    steps: int
    """Vehicle-steps compared."""
    mae_mps2: float
    brake_share: float
    """Share of AIM's vehicle-steps that brake."""
    brake_recall: float
    """Share of AIM's braking vehicle-steps at which the model brakes too."""
    brake_precision: float
    """Share of the model's braking vehicle-steps at which AIM brakes."""
    onset_recall: float
    """Share of the steps at which AIM starts to brake at which the model brakes."""

    def row(self) -> dict:
        return {k: round(v, 4) if isinstance(v, float) else v for k, v in asdict(self).items()}


def imitation(model_path: str, scenarios: int, env: EnvConfig = EnvConfig(), aim: AimConfig = AimConfig(),
              scenario: ScenarioConfig = ScenarioConfig(), stream: str = "test", seed: int = 0,
              expert: str = EXPERT) -> ImitationReport:
    """Play `scenarios` scenarios with the expert (any driving controller; AIM's built from `aim`) in this
    process and compare the model with it step by step."""
    expert_controller = make_controller(expert, sections={"aim": aim})
    return compare(expert_controller, DTController(model_path), scenarios, env, scenario, stream, seed)


def compare(expert: Controller, learner: Controller, scenarios: int, env: EnvConfig,
            scenario: ScenarioConfig, stream: str = "test", seed: int = 0) -> ImitationReport:
    """The expert drives; the learner's answers are compared with its commands."""
    shadow = _Shadow(expert, learner)
    sim = IntersectionEnv(env, "priority")
    onsets = []
    for i in range(scenarios):
        run_episode(sim, shadow, make_scenario(env.network, scenario, stream, seed, i))
        onsets.append(_onsets(shadow.pairs))
        shadow.pairs.clear()
    pairs = np.concatenate([p for p, _ in onsets])
    onset = np.concatenate([o for _, o in onsets])
    expert, model = pairs[:, 1], pairs[:, 2]
    e_brake, m_brake = expert < BRAKE_MPS2, model < BRAKE_MPS2
    return ImitationReport(steps=len(pairs), mae_mps2=float(np.abs(expert - model).mean()),
                           brake_share=float(e_brake.mean()),
                           brake_recall=float(m_brake[e_brake].mean()) if e_brake.any() else float("nan"),
                           brake_precision=float(e_brake[m_brake].mean()) if m_brake.any() else float("nan"),
                           onset_recall=float(m_brake[onset].mean()) if onset.any() else float("nan"))


def _onsets(steps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """One episode's pairs stacked, and which of them are a vehicle's first braking step after a step
    without braking (or after entering)."""
    braking_before: set[int] = set()
    onset = []
    for step in steps:
        now = set()
        for vehicle, expert, _ in step:
            brakes = expert < BRAKE_MPS2
            onset.append(brakes and int(vehicle) not in braking_before)
            if brakes:
                now.add(int(vehicle))
        braking_before = now
    return np.concatenate(steps), np.array(onset, dtype=bool)
