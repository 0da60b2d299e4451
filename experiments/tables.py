"""Summary tables of episode tables, and markdown without extra packages."""
from __future__ import annotations

import pandas as pd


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
        "stuck_rate": g["stuck"].mean().round(3),
        "max_abs_accel_mps2": g["max_abs_accel_mps2"].max().round(2),
        "interventions": g["interventions"].mean().round(3),
    }).reset_index()


def format_table(table: pd.DataFrame) -> str:
    """A markdown table, without needing the tabulate package."""
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join("" if v != v else str(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)
