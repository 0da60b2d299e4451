"""The tables of an experiment, in one registry, and markdown without extra packages.

A table is one entry of `TABLES`: its title, the evaluation settings it needs (see `experiments.plan`),
whether it wants one trained model per collision share, and the function that builds it from the
evaluations' episode tables.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import pandas as pd

from experiments.plan import evaluation_name, human_setting, other_network, settings
from experiments.registry import traits

if TYPE_CHECKING:
    from experiments.config import ExperimentConfig


SUMMARY_COLUMNS = ("network", "controller", "return", "length_s", "collision", "mean_delay_s", "stopped_share",
                   "stuck", "max_abs_accel_mps2", "interventions")
"""The episode columns `summary_table` reads."""


def summary_table(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per network and controller: means over scenarios, collision and stuck rates, and a filtered
    controller's interventions (empty for the others)."""
    g = episodes.groupby(["network", "controller"], sort=False)
    return pd.DataFrame({
        "episodes": g.size(),
        "avg_return": g["return"].mean().round(2),
        "avg_length_s": g["length_s"].mean().round(2),
        "collision_rate": g["collision"].mean().round(3),
        "mean_delay_s": g["mean_delay_s"].mean().round(2),
        "stopped_share": g["stopped_share"].mean().round(3),
        "stuck_rate": g["stuck"].mean().round(3),
        "max_abs_accel_mps2": g["max_abs_accel_mps2"].max().round(2),
        "interventions": g["interventions"].mean().round(3),
    }).reset_index()


def format_table(table: pd.DataFrame) -> str:
    """A markdown table, without needing the tabulate package; a missing value is an empty cell."""
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join("" if v is None or v != v else str(v) for v in row) + " |"
              for row in table.itertuples(index=False)]
    return "\n".join(lines)


def metrics_row(frame: pd.DataFrame) -> dict:
    return {"episodes": len(frame), "avg_return": round(frame["return"].mean(), 2),
            "avg_length_s": round(frame["length_s"].mean(), 2), "collision_rate": round(frame["collision"].mean(), 3),
            "mean_delay_s": round(frame["mean_delay_s"].mean(), 2), "stuck_rate": round(frame["stuck"].mean(), 3),
            **filter_row(frame)}


def filter_row(frame: pd.DataFrame) -> dict:
    """A filtered controller's interventions (share of driving vehicle-steps changed) and mean change;
    empty for the others."""
    if "interventions" not in frame or frame["interventions"].isna().all():
        return {"interventions": float("nan"), "mean_correction_mps2": float("nan")}
    return {"interventions": round(frame["interventions"].mean(), 3),
            "mean_correction_mps2": round(frame["mean_correction_mps2"].mean(), 2)}


def controllers(cfg: ExperimentConfig) -> list[str]:
    """Every row of the tables: the trained model's (alone and filtered), then the baselines."""
    return [*cfg.evaluate.dt_controllers, *cfg.evaluate.baselines]


def frame_of(cfg: ExperimentConfig, frames: dict, setting: str, controller: str) -> pd.DataFrame | None:
    """The episodes of `controller` in `setting` (the DT: the one of evaluate.model_share), if run."""
    return frames.get(evaluation_name(setting, controller, cfg.evaluate.model_share))


def table_i(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    rows = [{"controller": dt, "collision_share": s, **metrics_row(frames[evaluation_name("test", dt, s)])}
            for s in cfg.evaluate.collision_shares for dt in cfg.evaluate.dt_controllers]
    rows += [{"controller": c, "collision_share": float("nan"), **metrics_row(f)}
             for c in cfg.evaluate.baselines if (f := frame_of(cfg, frames, "test", c)) is not None]
    return pd.DataFrame(rows)


def table_ii_scenarios(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    """Per scenario of the training distribution: length, return and collision of every controller."""
    parts = {c: f for c in controllers(cfg) if (f := frame_of(cfg, frames, "train", c)) is not None}
    out = None
    for name, f in parts.items():
        f = f[["scenario", "length_s", "return", "collision"]].rename(
            columns={"length_s": f"{name}_length_s", "return": f"{name}_return", "collision": f"{name}_collision"})
        out = f if out is None else out.merge(f, on="scenario")
    return out


def rival(cfg: ExperimentConfig) -> str | None:
    """The baseline the trained model is judged against scenario by scenario: the dataset's expert if
    it is measured, else the first `reference` baseline (AIM by default)."""
    baselines = cfg.evaluate.baselines
    if cfg.dataset.expert in baselines:
        return cfg.dataset.expert
    return next((c for c in baselines if traits(c).reference), None)


def table_ii(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    """Scenarios grouped by whether the trained model (the first of evaluate.dt_controllers) beats its
    rival (shorter episode, no collision): mean and standard deviation of each controller's length and
    return within each group; the groups show the model's rows and the `reference` ones."""
    s = table_ii_scenarios(cfg, frames)
    learned, expert = cfg.evaluate.dt_controllers[0], rival(cfg)
    if expert is None:
        return pd.DataFrame()
    crashed, mine, theirs = s[f"{learned}_collision"].astype(bool), s[f"{learned}_length_s"], s[f"{expert}_length_s"]
    name = expert.upper()
    groups = {f"DT faster than {name}": ~crashed & (mine < theirs), f"DT not faster than {name}": ~crashed & (mine >= theirs),
              "DT collides": crashed, "all scenarios": pd.Series(True, index=s.index)}
    every = [c for c in controllers(cfg) if f"{c}_length_s" in s]
    shown = [c for c in (*cfg.evaluate.dt_controllers, *(c for c in cfg.evaluate.baselines if traits(c).reference))
             if c in every]
    rows = []
    for group, sel in groups.items():
        for c in every if group == "all scenarios" else shown:
            g = s[sel]
            rows.append({"group": group, "controller": c, "scenarios": int(sel.sum()),
                         "length_mean_s": round(g[f"{c}_length_s"].mean(), 2),
                         "length_std_s": round(g[f"{c}_length_s"].std(ddof=0), 2),
                         "return_mean": round(g[f"{c}_return"].mean(), 2),
                         "return_std": round(g[f"{c}_return"].std(ddof=0), 2),
                         "collision_rate": round(g[f"{c}_collision"].astype(bool).mean(), 3) if len(g) else float("nan")})
    return pd.DataFrame(rows)


def table_iii(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    ev = cfg.evaluate
    rows = []
    for c in controllers(cfg):
        for setting, noise in (("test", 0.0), ("noise", ev.speed_noise)):
            f = frame_of(cfg, frames, setting, c)
            if f is not None:
                rows.append({"controller": c, "velocity_noise": noise, **metrics_row(f)})
    return pd.DataFrame(rows)


def table_iv(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    ev = cfg.evaluate
    rows = []
    for c in controllers(cfg):
        for setting, label in (("test", "single interaction"), ("continuous", f"continuous, {ev.continuous_s:g} s")):
            f = frame_of(cfg, frames, setting, c)
            if f is None:
                continue
            served = max(1, f["vehicles_entered"].sum())
            rows.append({"traffic": label, "controller": c, "episodes": len(f),
                         "vehicles_per_episode": round(f["vehicles_entered"].mean(), 1),
                         "return_per_vehicle": round(f["return"].sum() / served, 2),
                         "collision_rate": round(f["collision"].mean(), 3),
                         "collisions_per_vehicle": round(f["collisions"].sum() / served, 4),
                         "collisions_per_5_vehicles": round(5 * f["collisions"].sum() / served, 3),
                         "mean_delay_s": round(f["mean_delay_s"].mean(), 2), "stuck_rate": round(f["stuck"].mean(), 3),
                         **filter_row(f)})
    return pd.DataFrame(rows)


def table_v(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    rows = []
    for setting in TABLES["V"].settings(cfg):
        kw = settings(cfg)[setting]
        label = f"{kw.get('network', cfg.env.network)}, {kw.get('vehicles', cfg.scenario.n_vehicles)} vehicles"
        for c in controllers(cfg):
            f = frame_of(cfg, frames, setting, c)
            if f is not None:
                rows.append({"setting": label, "controller": c, **metrics_row(f)})
    return pd.DataFrame(rows)


def table_vi(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    """Per share of human drivers and controller: the test scenarios' metrics, the mean delay of the
    commanded vehicles and of the human drivers apart (which of them the coordination costs or saves
    time), the share of episodes with a collision involving a human driver, and the mean length against
    the best of SUMO's own rules in the same row (negative: shorter)."""
    rows = []
    for share in cfg.evaluate.human_shares:
        setting = human_setting(cfg, share)
        found = {c: f for c in controllers(cfg) if (f := frame_of(cfg, frames, setting, c)) is not None}
        sumo = [f["length_s"].mean() for c, f in found.items() if not traits(c).drives]
        for c, f in found.items():
            rows.append({"human_share": share, "controller": c, **metrics_row(f),
                         "delay_automated_s": round(f["mean_delay_automated_s"].mean(), 2),
                         "delay_human_s": round(f["mean_delay_human_s"].mean(), 2),
                         "collision_with_human": round(f["collision_with_human"].mean(), 3),
                         "length_vs_sumo_s": round(f["length_s"].mean() - min(sumo), 2) if sumo else float("nan")})
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class Table:
    """One table of `intersect run`: what it is called, which settings it needs, how it is built."""

    title: str
    settings: Callable[[ExperimentConfig], list[str]]
    build: Callable[[ExperimentConfig, dict], pd.DataFrame]
    per_share: bool = False
    """It needs one trained model per evaluate.collision_shares, not only evaluate.model_share's."""


TABLES: dict[str, Table] = {
    "I": Table("Table I: collision-data share (one DT per share; test scenarios)", lambda cfg: ["test"], table_i,
               per_share=True),
    "II": Table("Table II: DT against AIM and the optimal schedule, scenario by scenario (training distribution)",
                lambda cfg: ["train"], table_ii),
    "III": Table("Table III: velocity noise (executed speed x (1 + u), u ~ U[-u_max, u_max] per vehicle per step)",
                 lambda cfg: ["test", "noise"], table_iii),
    "IV": Table("Table IV: continuous flow (Poisson arrivals, at most max_in_area vehicles in the network at once) "
                "against single interactions; in continuous flow a collision takes its vehicles out and the run goes "
                "on (collision_rate: runs with any), in single interactions it ends the episode",
                lambda cfg: ["test", "continuous"], table_iv),
    "V": Table("Table V: other traffic and intersection (DT trained on the experiment's own setting)",
               lambda cfg: [f"{cfg.env.network}-3", f"{other_network(cfg)}-{cfg.scenario.n_vehicles}"], table_v),
    "VI": Table("Table VI: mixed traffic (each vehicle human-driven with probability human_share, driver "
                "imperfection evaluate.human_sigma: SUMO's driver model moves it, nobody commands it; "
                "length_vs_sumo_s: against the best of SUMO's rules)",
                lambda cfg: list(dict.fromkeys(human_setting(cfg, p) for p in cfg.evaluate.human_shares)), table_vi),
}


def needed_settings(cfg: ExperimentConfig) -> dict[str, bool]:
    """Setting -> whether some requested table wants it with one model per collision share."""
    out: dict[str, bool] = {}
    for name in cfg.evaluate.tables:
        for setting in TABLES[name].settings(cfg):
            out[setting] = out.get(setting, False) or TABLES[name].per_share
    return out


def needs_every_share(cfg: ExperimentConfig) -> bool:
    return any(TABLES[name].per_share for name in cfg.evaluate.tables)
