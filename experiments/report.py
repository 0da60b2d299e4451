"""The tables, figures and replays of a finished experiment, from its per-scenario episode tables."""
from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd

from experiments.plan import job
from experiments.registry import traits
from experiments.simulate import TRAJECTORY_COLUMNS, run_chunk, write_csv_atomic
from experiments.tables import TABLES, format_table, rival, table_ii_scenarios

if TYPE_CHECKING:
    from experiments.config import ExperimentConfig

def write(cfg: ExperimentConfig, out: Path, frames: dict, model: Path, runner) -> dict[str, pd.DataFrame]:
    ev = cfg.evaluate
    tables = {name: TABLES[name].build(cfg, frames) for name in ev.tables}
    for name, table in tables.items():
        write_csv_atomic(table, out / f"table_{name}.csv")
    per_scenario = None
    if "II" in ev.tables:  # the scenario-by-scenario comparison behind Table II and the figures
        per_scenario = table_ii_scenarios(cfg, frames)
        write_csv_atomic(per_scenario, out / "table_II_scenarios.csv")
    figures = write_figures(cfg, out, model, per_scenario)
    lines = [f"# Experiment {cfg.name}", "",
             f"{ev.scenarios} scenarios per table; {cfg.scenario.n_vehicles} vehicles on {cfg.env.network} "
             f"unless the table says otherwise. The DT of Tables II, III and V was trained with collision share "
             f"{ev.model_share}; dt+filter is the same model behind the safety filter (interventions: share of "
             f"driving vehicle-steps it changed); bc is behaviour cloning, an MLP on the last "
             f"{cfg.bc.history_steps} states trained on the same data with the same steps. Lengths in s; a "
             f"single interaction ends at a collision.", ""]
    for name, table in tables.items():
        lines += [f"## {TABLES[name].title}", "", format_table(table), ""]
    if figures:
        lines += ["## Figures", ""] + [f"- `{f}`" for f in figures] + [""]
    if runner.log:
        lines += ["## This run", ""] + [f"- {line}" for line in runner.log] + [""]
    (out / "summary.md").write_text("\n".join(lines))
    print("\n".join(lines[:-1]))
    return tables


# ---- figures and replays -------------------------------------------------------------------------------
def highlighted(per_scenario: pd.DataFrame | None, learned: str, expert: str) -> dict[str, int]:
    """The scenario where the trained model gains most on the expert and the one where it loses most
    (a collision, if any)."""
    if per_scenario is None or f"{expert}_length_s" not in per_scenario or per_scenario.empty:
        return {}
    s = per_scenario
    gain = s[f"{expert}_length_s"] - s[f"{learned}_length_s"]
    ok = ~s[f"{learned}_collision"].astype(bool)
    out = {}
    if ok.any():
        out["gain"] = int(s.loc[gain[ok].idxmax(), "scenario"])
    crashed = s[~ok]
    out["loss"] = int(crashed["scenario"].iloc[0]) if len(crashed) else int(s.loc[gain[ok].idxmin(), "scenario"])
    return out


def _trajectories(cfg: ExperimentConfig, controller: str, index: int, model: Path, **kw) -> pd.DataFrame:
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
    learned, expert = cfg.evaluate.dt_controllers[0], rival(cfg)
    for label, index in ({} if expert is None else highlighted(per_scenario, learned, expert)).items():
        trajs = {c: _trajectories(cfg, c, index, model, stream="train") for c in (learned, expert)}
        fig, axes = plt.subplots(2, 2, figsize=(10, 8))
        for col, (c, t) in enumerate(trajs.items()):
            for v, g in t.groupby("vehicle"):
                axes[0, col].plot(g["x_m"], g["y_m"], label=f"{v}: {g['route'].iloc[0]}")
                axes[1, col].plot(g["time_s"], g["speed_mps"], label=str(v))
            axes[0, col].set(title=f"{c}, scenario {index}", xlabel="x [m]", ylabel="y [m]", aspect="equal")
            axes[1, col].set(xlabel="time [s]", ylabel="speed [m/s]")
            axes[0, col].legend(fontsize=7)
        fig.suptitle(f"Scenario where the DT {'gains' if label == 'gain' else 'loses'} most against {expert}")
        fig.tight_layout()
        fig.savefig(out / f"fig3_{label}.png", dpi=110)
        plt.close(fig)
        written.append(f"fig3_{label}.png")
        for c, t in trajs.items():
            written.append(write_fcd(cfg, out / "fcd", f"{label}-scenario{index}-{c}", t))
    if "III" in cfg.evaluate.tables:
        index = 0
        clean = _trajectories(cfg, learned, index, model)
        noisy = _trajectories(cfg, learned, index, model, noise=cfg.evaluate.speed_noise)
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
