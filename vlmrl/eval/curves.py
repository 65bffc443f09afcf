"""Learning curves from training runs' progress.csv: one panel per metric, one line per run.

`plot_training_curves({"VLM-RL": "runs/a", "Chen-SAC": "runs/b"}, ["metrics/AS", "metrics/RC"], "out.png")`
plots against env steps (or, with `x="time/elapsed_s"`, wall-clock minutes).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

TITLES = {
    "metrics/AS": "AS: average speed (km/h)",
    "metrics/RC": "RC: routes completed per episode",
    "metrics/TD": "TD: distance per episode (m)",
    "metrics/CR": "CR: collision rate",
    "metrics/CS": "CS: collision speed (km/h)",
    "metrics/DCF": "DCF: collisions per km (per episode)",
    "metrics/TCF": "TCF: collisions per 1,000 steps (per episode)",
    "reward/mean": "mean labelled reward per step",
    "semantic/score_mean": "mean semantic score",
    "train/ent_coef": "SAC temperature (ent_coef)",
}


def read_progress(run_dir: str | Path) -> dict[str, np.ndarray]:
    """progress.csv as float columns (empty cells become NaN)."""
    with open(Path(run_dir) / "progress.csv") as handle:
        rows = list(csv.DictReader(handle))
    columns: dict[str, np.ndarray] = {}
    for key in rows[0] if rows else []:
        columns[key] = np.array([_number(row.get(key, "")) for row in rows])
    return columns


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def plot_training_curves(
    runs: dict[str, str | Path],
    metrics: list[str],
    out: str | Path,
    x: str = "time/total_timesteps",
    title: str | None = None,
) -> Path:
    """A row of panels (one per metric) with one line per run; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4), squeeze=False)
    data = {label: read_progress(run_dir) for label, run_dir in runs.items()}
    for ax, metric in zip(axes[0], metrics, strict=True):
        for label, columns in data.items():
            if metric not in columns:
                continue
            xs = columns[x] / (60.0 if x == "time/elapsed_s" else 1.0)
            ys = columns[metric]
            keep = ~np.isnan(ys)
            ax.plot(xs[keep], ys[keep], label=label, linewidth=1.6)
        ax.set_title(TITLES.get(metric, metric), fontsize=10)
        ax.set_xlabel("wall-clock minutes" if x == "time/elapsed_s" else "env steps")
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
