"""What an experiment evaluates: named settings (the scenarios and perturbations a table's rows
share), one `SimulateJob` per controller and setting, and the names their CSVs take.

`experiments.tables` says which settings each table needs, `experiments.run` runs the evaluations
and `experiments.report` reads them back by the same names.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from dt.config import DT_KIND
from experiments.registry import traits
from experiments.simulate import SimulateJob

if TYPE_CHECKING:
    from experiments.config import ExperimentConfig


@dataclass(frozen=True)
class Evaluation:
    """One controller on one set of scenarios: a CSV under episodes/."""

    name: str
    job: SimulateJob
    model_stage: str | None = None
    """Stage name of the model a trained controller uses."""


def other_network(cfg: ExperimentConfig) -> str:
    return "three_way" if cfg.env.network == "four_way" else "four_way"


def settings(cfg: ExperimentConfig) -> dict[str, dict]:
    """Named evaluation settings: keyword arguments of `job` beyond the controller."""
    n = cfg.scenario.n_vehicles
    named = {"test": {}, "train": {"stream": "train"}, "noise": {"noise": cfg.evaluate.speed_noise},
             "continuous": {"flow": True}, f"{cfg.env.network}-3": {"vehicles": 3},
             f"{other_network(cfg)}-{n}": {"network": other_network(cfg)}}
    for share in cfg.evaluate.human_shares:
        named.setdefault(human_setting(cfg, share), {"humans": share})
    return named


def human_setting(cfg: ExperimentConfig, share: float) -> str:
    """Table VI's setting of human share `share`: the test scenarios themselves where they are that mix."""
    own = cfg.scenario
    if share == own.human_share and (share == 0 or cfg.evaluate.human_sigma == own.human_sigma):
        return "test"
    return f"humans-{share:.2f}"


def job(cfg: ExperimentConfig, controller: str, *, stream: str = "test", network: str | None = None,
        vehicles: int | None = None, noise: float = 0.0, model: Path | None = None,
        trajectories: bool = False, flow: bool = False, humans: float | None = None) -> SimulateJob:
    """The simulation of `controller` in one setting, with the experiment's env, scenario, AIM and filter;
    `humans`: that share of human drivers, of evaluate.human_sigma."""
    ev = cfg.evaluate
    env = replace(cfg.env, network=network or cfg.env.network, speed_noise=noise)
    scenario = replace(cfg.scenario, n_vehicles=vehicles or cfg.scenario.n_vehicles)
    if humans is not None:
        scenario = replace(scenario, human_share=humans, human_sigma=ev.human_sigma)
    scenarios = ev.scenarios
    if flow:
        env = replace(env, max_in_area=ev.max_in_area, admit_until_s=ev.continuous_s,
                      max_episode_s=ev.continuous_s + 120.0, end_on_collision=not ev.continuous_remove_collided,
                      remove_collided=ev.continuous_remove_collided)
        scenario = replace(scenario, flow_s=ev.continuous_s, flow_rate_vps=ev.arrival_rate_vps)
        scenarios = ev.continuous_episodes
    return SimulateJob(controller=controller, scenarios=scenarios, seed=ev.seed if stream == "test" else ev.train_seed,
                       stream=stream, env=env, scenario=scenario, trajectories=trajectories,
                       model_path=None if model is None else str(model), batch=ev.batch,
                       target_return=ev.target_return or None, filter=cfg.filter, aim=cfg.aim)


def evaluation_name(setting: str, controller: str, share: float | None = None) -> str:
    """Name of an evaluation (and of its CSV): setting and controller, and a trained model's collision share."""
    if traits(controller).needs_model:
        return f"{setting}-{controller}-collision-{share:.2f}"
    return f"{setting}-{controller}"


def model_stage(cfg: ExperimentConfig, share: float, kind: str = DT_KIND) -> tuple[str, str]:
    """Stage name and results sub-folder of the model of `kind` trained with collision share `share`
    (behaviour cloning's in the DT's folder, under bc/)."""
    if abs(share - cfg.evaluate.model_share) < 1e-12:
        stage, sub = "model", "model"
    else:
        stage, sub = f"model-collision-{share:.2f}", f"models/collision-{share:.2f}"
    return (stage, sub) if kind == DT_KIND else (f"{stage}-{kind}", f"{sub}/{kind}")


def model_kinds(cfg: ExperimentConfig) -> list[str]:
    """The kinds of model the experiment's learned rows are built from (the DT's always: selection, the
    figures and Table II's groups read it)."""
    return list(dict.fromkeys([DT_KIND, *(traits(c).model_kind for c in cfg.evaluate.dt_controllers)]))


def runs_in(controller: str, kw: dict, cfg: ExperimentConfig) -> bool:
    """Whether a baseline belongs in a setting: noise perturbs driven speeds only, and a controller
    runs only the traffic it says it handles."""
    t = traits(controller)
    if "noise" in kw and not t.drives:
        return False
    if not t.human_drivers and kw.get("humans", cfg.scenario.human_share) > 0:
        return False
    return kw.get("vehicles", cfg.scenario.n_vehicles) <= t.max_vehicles and (t.continuous or not kw.get("flow"))


def evaluations(cfg: ExperimentConfig, needed: dict[str, bool], models: dict[float, dict[str, Path]]) -> list[Evaluation]:
    """Every evaluation of the settings in `needed` (setting -> one trained model per collision share,
    else only evaluate.model_share's), each once: the trained models' rows and the baselines.
    `models`: per collision share, each kind's model folder."""
    ev = cfg.evaluate
    wanted: dict[str, Evaluation] = {}
    for setting, per_share in needed.items():
        kw = settings(cfg)[setting]
        for share in (models if per_share else [ev.model_share]):
            for learned in ev.dt_controllers:
                name, kind = evaluation_name(setting, learned, share), traits(learned).model_kind
                wanted.setdefault(name, Evaluation(name, job(cfg, learned, model=models[share][kind], **kw),
                                                   model_stage(cfg, share, kind)[0]))
        for controller in ev.baselines:
            if runs_in(controller, kw, cfg):
                name = evaluation_name(setting, controller)
                wanted.setdefault(name, Evaluation(name, job(cfg, controller, **kw)))
    return list(wanted.values())
