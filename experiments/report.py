"""The tables, figures and replays of a finished experiment, from its per-scenario episode tables."""
from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd

from experiments.config import ExperimentConfig
from experiments.registry import traits
from experiments.simulate import run_chunk, write_csv_atomic
from experiments.tables import format_table

METRICS = ("episodes", "avg_return", "avg_length_s", "collision_rate", "mean_delay_s", "stuck_rate")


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
    from experiments.run import evaluation_name

    return frames.get(evaluation_name(setting, controller, cfg.evaluate.model_share))


def table_i(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    from experiments.run import evaluation_name

    rows = [{"controller": dt, "collision_share": s, **metrics_row(frames[evaluation_name("test", dt, s)])}
            for s in cfg.evaluate.collision_shares for dt in cfg.evaluate.dt_controllers]
    rows += [{"controller": c, "collision_share": float("nan"), **metrics_row(frame_of(cfg, frames, "test", c))}
             for c in cfg.evaluate.baselines]
    return pd.DataFrame(rows)


def table_ii_scenarios(cfg: ExperimentConfig, frames: dict) -> pd.DataFrame:
    """Per scenario of the training distribution: length, return and collision of every controller."""
    parts = {c: frame_of(cfg, frames, "train", c) for c in controllers(cfg)}
    out = None
    for name, f in parts.items():
        f = f[["scenario", "length_s", "return", "collision"]].rename(
            columns={"length_s": f"{name}_length_s", "return": f"{name}_return", "collision": f"{name}_collision"})
        out = f if out is None else out.merge(f, on="scenario")
    return out


def table_ii(cfg: ExperimentConfig, per_scenario: pd.DataFrame) -> pd.DataFrame:
    """Scenarios grouped by whether the DT beats AIM (shorter episode, no collision): mean and standard
    deviation of each controller's length and return within each group."""
    s = per_scenario
    if "aim_length_s" not in s:
        return pd.DataFrame()
    crashed = s["dt_collision"].astype(bool)
    groups = {"DT faster than AIM": ~crashed & (s["dt_length_s"] < s["aim_length_s"]),
              "DT not faster than AIM": ~crashed & (s["dt_length_s"] >= s["aim_length_s"]),
              "DT collides": crashed, "all scenarios": pd.Series(True, index=s.index)}
    every = controllers(cfg)
    rows = []
    for group, sel in groups.items():
        for c in every if group == "all scenarios" else [c for c in ("dt", "dt+filter", "aim", "optimal") if c in every]:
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
    from experiments.run import settings, table_settings

    rows = []
    for setting in table_settings(cfg)["V"]:
        kw = settings(cfg)[setting]
        label = f"{kw.get('network', cfg.env.network)}, {kw.get('vehicles', cfg.scenario.n_vehicles)} vehicles"
        for c in controllers(cfg):
            f = frame_of(cfg, frames, setting, c)
            if f is not None:
                rows.append({"setting": label, "controller": c, **metrics_row(f)})
    return pd.DataFrame(rows)


TITLES = {
    "I": "Table I: collision-data share (one DT per share; test scenarios)",
    "II": "Table II: DT against AIM and the optimal schedule, scenario by scenario (training distribution)",
    "III": "Table III: velocity noise (executed speed x (1 + u), u ~ U[-u_max, u_max] per vehicle per step)",
    "IV": "Table IV: continuous flow (Poisson arrivals, at most max_in_area vehicles in the network at once) "
          "against single interactions; in continuous flow a collision takes its vehicles out and the run goes on "
          "(collision_rate: runs with any), in single interactions it ends the episode",
    "V": "Table V: other traffic and intersection (DT trained on the experiment's own setting)",
}


def write(cfg: ExperimentConfig, out: Path, frames: dict, model: Path, runner) -> dict[str, pd.DataFrame]:
    tables: dict[str, pd.DataFrame] = {}
    ev = cfg.evaluate
    per_scenario = None
    if "I" in ev.tables:
        tables["I"] = table_i(cfg, frames)
    if "II" in ev.tables:
        per_scenario = table_ii_scenarios(cfg, frames)
        write_csv_atomic(per_scenario, out / "table_II_scenarios.csv")
        tables["II"] = table_ii(cfg, per_scenario)
    if "III" in ev.tables:
        tables["III"] = table_iii(cfg, frames)
    if "IV" in ev.tables:
        tables["IV"] = table_iv(cfg, frames)
    if "V" in ev.tables:
        tables["V"] = table_v(cfg, frames)
    for name, table in tables.items():
        write_csv_atomic(table, out / f"table_{name}.csv")
    figures = write_figures(cfg, out, model, per_scenario)
    lines = [f"# Experiment {cfg.name}", "",
             f"{ev.scenarios} scenarios per table; {cfg.scenario.n_vehicles} vehicles on {cfg.env.network} "
             f"unless the table says otherwise. The DT of Tables II, III and V was trained with collision share "
             f"{ev.model_share}; dt+filter is the same model behind the safety filter (interventions: share of "
             f"driving vehicle-steps it changed). Lengths in s; a single interaction ends at a collision.", ""]
    for name, table in tables.items():
        lines += [f"## {TITLES[name]}", "", format_table(table.fillna("")), ""]
    if figures:
        lines += ["## Figures", ""] + [f"- `{f}`" for f in figures] + [""]
    if runner.log:
        lines += ["## This run", ""] + [f"- {line}" for line in runner.log] + [""]
    (out / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines[:-1]))
    return tables


# ---- figures and replays -------------------------------------------------------------------------------
def highlighted(per_scenario: pd.DataFrame | None) -> dict[str, int]:
    """The scenario where the DT gains most on AIM and the one where it loses most (a collision, if any)."""
    if per_scenario is None or "aim_length_s" not in per_scenario or per_scenario.empty:
        return {}
    s = per_scenario
    gain = s["aim_length_s"] - s["dt_length_s"]
    ok = ~s["dt_collision"].astype(bool)
    out = {}
    if ok.any():
        out["gain"] = int(s.loc[gain[ok].idxmax(), "scenario"])
    crashed = s[~ok]
    out["loss"] = int(crashed["scenario"].iloc[0]) if len(crashed) else int(s.loc[gain[ok].idxmin(), "scenario"])
    return out


def _trajectories(cfg: ExperimentConfig, controller: str, index: int, model: Path, **kw) -> pd.DataFrame:
    from experiments.run import job
    from experiments.simulate import TRAJECTORY_COLUMNS

    j = replace(job(cfg, controller, model=model if traits(controller).needs_model else None, trajectories=True,
                    **kw), batch=1)
    (_, rows), = run_chunk(j, [index])
    return pd.DataFrame(rows, columns=list(TRAJECTORY_COLUMNS))


def write_figures(cfg: ExperimentConfig, out: Path, model: Path, per_scenario: pd.DataFrame | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    if (model / "loss.png").is_file():
        shutil.copyfile(model / "loss.png", out / "training_loss.png")
        written.append("training_loss.png")
    for label, index in highlighted(per_scenario).items():
        trajs = {c: _trajectories(cfg, c, index, model, stream="train") for c in ("dt", "aim")}
        fig, axes = plt.subplots(2, 2, figsize=(10, 8))
        for col, (c, t) in enumerate(trajs.items()):
            for v, g in t.groupby("vehicle"):
                axes[0, col].plot(g["x_m"], g["y_m"], label=f"{v}: {g['route'].iloc[0]}")
                axes[1, col].plot(g["time_s"], g["speed_mps"], label=str(v))
            axes[0, col].set(title=f"{c}, scenario {index}", xlabel="x [m]", ylabel="y [m]", aspect="equal")
            axes[1, col].set(xlabel="time [s]", ylabel="speed [m/s]")
            axes[0, col].legend(fontsize=7)
        fig.suptitle(f"Scenario where the DT {'gains' if label == 'gain' else 'loses'} most against AIM")
        fig.tight_layout()
        fig.savefig(out / f"fig3_{label}.png", dpi=110)
        plt.close(fig)
        written.append(f"fig3_{label}.png")
        for c, t in trajs.items():
            written.append(write_fcd(cfg, out / "fcd", f"{label}-scenario{index}-{c}", t))
    if "III" in cfg.evaluate.tables:
        index = 0
        clean = _trajectories(cfg, "dt", index, model)
        noisy = _trajectories(cfg, "dt", index, model, noise=cfg.evaluate.speed_noise)
        fig, ax = plt.subplots(figsize=(8, 4))
        for v, g in clean.groupby("vehicle"):
            line, = ax.plot(g["time_s"], g["speed_mps"], label=f"vehicle {v}")
            h = noisy[noisy["vehicle"] == v]
            ax.plot(h["time_s"], h["speed_mps"], ls="--", color=line.get_color())
        ax.set(title=f"DT speeds, test scenario {index}: solid without noise, dashed with u_max = "
                     f"{cfg.evaluate.speed_noise}", xlabel="time [s]", ylabel="speed [m/s]")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "fig4_noise.png", dpi=110)
        plt.close(fig)
        written.append("fig4_noise.png")
    return written


def write_fcd(cfg: ExperimentConfig, folder: Path, name: str, traj: pd.DataFrame) -> str:
    """An FCD file of one episode and a config that replays it in sumo-gui (`sumo-gui -c NAME.sumocfg`)
    on a copy of the net, through SUMO's fcd-replay device."""
    from sumo_bridge.netbuild import net_file
    from sumo_bridge.routes import load_routes, route_id

    folder.mkdir(parents=True, exist_ok=True)
    net = net_file(cfg.env.network)
    shutil.copyfile(net, folder / f"{cfg.env.network}.net.xml")
    routes = load_routes(net, cfg.env.network)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<fcd-export>"]
    for time_s, step in traj.groupby("time_s", sort=True):
        lines.append(f'    <timestep time="{time_s:.2f}">')
        for row in step.itertuples(index=False):
            route = routes[route_id(*row.route.split("_to_"))]
            k = int(np.searchsorted(route.lane_start_m, row.route_pos_m, side="right") - 1)
            pos = row.route_pos_m - float(route.lane_start_m[k])
            lines.append(f'        <vehicle id={quoteattr("v%02d" % row.vehicle)} x="{row.x_m:.2f}" y="{row.y_m:.2f}" '
                         f'angle="{row.angle_deg:.2f}" speed="{row.speed_mps:.2f}" pos="{pos:.2f}" '
                         f'lane={quoteattr(route.lanes[k])}/>')
        lines.append("    </timestep>")
    lines.append("</fcd-export>")
    (folder / f"{name}.fcd.xml").write_text("\n".join(lines) + "\n")
    end = float(traj["time_s"].max()) + 1.0 if len(traj) else 1.0
    (folder / f"{name}.sumocfg").write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<configuration>\n'
        f'    <input><net-file value="{cfg.env.network}.net.xml"/></input>\n'
        f'    <time><begin value="0"/><end value="{end:.1f}"/><step-length value="{cfg.env.dt_s}"/></time>\n'
        f'    <fcd-replay-device><device.fcd-replay.file value="{name}.fcd.xml"/></fcd-replay-device>\n'
        "</configuration>\n")
    return f"fcd/{name}.sumocfg"
