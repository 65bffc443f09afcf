"""Learning curves like the paper's Figs. 6-9: per method a mean line and a ±1 std band over its seeds.

One panel per metric (training AS, RC, TD, CR, CS, DCF, TCF from progress.csv; validation SR from
validation.csv), against env steps or wall-clock minutes; and per method its training collisions split
by manner (progress.csv's `collided_by/*`), against env steps. Runs log at their own steps and times, so
each run is interpolated onto the union of its group's x values, inside its own logged range only (no
extrapolation); the mean needs one run at an x, the band two.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from vlmrl.core.collision_manner import COLLISION_MANNERS
from vlmrl.report.runs import Group, Run

STEPS = "time/total_timesteps"
ELAPSED = "time/elapsed_s"
VALIDATION_SR = "validation/SR"
# CR counts collisions per episode, so it rises as episodes grow longer; DCF and TCF count them per km and
# per 1,000 steps, which is how safety shows while skill rises (docs/results).
PANELS = (
    "metrics/AS",
    "metrics/RC",
    "metrics/TD",
    VALIDATION_SR,
    "metrics/CR",
    "metrics/CS",
    "metrics/DCF",
    "metrics/TCF",
)
PANEL_TITLES = {
    "metrics/AS": "AS: average speed (km/h)",
    "metrics/RC": "RC: routes completed per episode",
    "metrics/TD": "TD: distance per episode (m)",
    VALIDATION_SR: "SR on validation routes",
    "metrics/CR": "CR: collision rate",
    "metrics/CS": "CS: collision speed (km/h)",
    "metrics/DCF": "DCF: collisions per km (per episode)",
    "metrics/TCF": "TCF: collisions per 1,000 steps (per episode)",
}
Y_LABELS = {
    "metrics/AS": "km/h",
    "metrics/RC": "routes",
    "metrics/TD": "m",
    "metrics/CR": "fraction of episodes",
    "metrics/CS": "km/h",
    "metrics/DCF": "collisions / km",
    "metrics/TCF": "collisions / 1,000 steps",
    VALIDATION_SR: "fraction of routes",
}
X_LABELS = {"steps": "env steps", "minutes": "wall-clock minutes"}
# progress.csv's share of the last 100 training episodes ended by a vehicle collision of each manner, and
# of those whose car hit stood.
MANNER_METRIC = "collided_by/{}"
PARTNER_STANDING = "collided_by/partner_standing"
MANNER_COLORS = dict(zip(COLLISION_MANNERS, ("C0", "C1", "C2", "C3", "C4", "0.6"), strict=True))


def run_series(run: Run, metric: str, x: str) -> tuple[np.ndarray, np.ndarray]:
    """(xs, ys) of one run's finite values of a metric, x in env steps or wall-clock minutes."""
    empty = np.zeros(0), np.zeros(0)
    progress = run.progress or {}
    if metric == VALIDATION_SR:
        table = run.validation or {}
        if "step" not in table or "SR" not in table:
            return empty
        xs, ys = table["step"], table["SR"]
        if x == "minutes":
            steps, elapsed = progress.get(STEPS), progress.get(ELAPSED)
            if steps is None or elapsed is None:
                return empty
            keep = np.isfinite(steps) & np.isfinite(elapsed)
            if not keep.any():
                return empty
            xs = np.interp(xs, steps[keep], elapsed[keep]) / 60.0
    else:
        if metric not in progress or STEPS not in progress:
            return empty
        ys = progress[metric]
        xs = progress[STEPS] if x == "steps" else progress.get(ELAPSED, np.full(len(ys), np.nan)) / 60.0
    keep = np.isfinite(xs) & np.isfinite(ys)
    order = np.argsort(xs[keep], kind="stable")
    return xs[keep][order], ys[keep][order]


def group_curve(group: Group, metric: str, x: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(grid, mean, std, runs with data): runs interpolated onto the union of their x values."""
    series = [s for s in (run_series(run, metric, x) for run in group.runs) if len(s[0])]
    if not series:
        return np.zeros(0), np.zeros(0), np.zeros(0), 0
    grid = np.unique(np.concatenate([xs for xs, _ in series]))
    stack = np.full((len(series), len(grid)), np.nan)
    for row, (xs, ys) in enumerate(series):
        inside = (grid >= xs[0]) & (grid <= xs[-1])
        stack[row, inside] = np.interp(grid[inside], xs, ys)
    counts = np.isfinite(stack).sum(axis=0)
    with np.errstate(invalid="ignore"):
        total = np.nansum(stack, axis=0)
        mean = np.where(counts > 0, total / np.maximum(counts, 1), np.nan)
        squares = np.nansum((stack - mean) ** 2, axis=0)
        std = np.where(counts > 1, np.sqrt(squares / np.maximum(counts - 1, 1)), np.nan)
    return grid, mean, std, len(series)


def plot_learning_curves(groups: list[Group], x: str, out: Path) -> Path:
    """A 2 × 4 grid of panels, one line (and band) per group, one legend below them; returns the PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    rows = math.ceil(len(PANELS) / columns)
    legend_columns = min(len(groups), 4)
    legend_rows = math.ceil(len(groups) / legend_columns) if groups else 0
    height = 3.1 * rows + 0.3 * legend_rows + 0.6
    fig, axes = plt.subplots(rows, columns, figsize=(4.6 * columns, height), squeeze=False)
    cmap = plt.get_cmap("tab10" if len(groups) <= 10 else "tab20")
    colors = [cmap(i) for i in range(cmap.N)]
    computed = {(m, i): group_curve(g, m, x) for m in PANELS for i, g in enumerate(groups)}
    x_max = max((float(c[0][-1]) for c in computed.values() if c[3]), default=1.0)
    for ax, metric in zip(axes.flat, PANELS, strict=False):
        drawn = False
        for index, group in enumerate(groups):
            grid, mean, std, n = computed[(metric, index)]
            if not n:
                continue
            color = colors[index % len(colors)]
            label = f"{group.label} (n={len(group.runs)})"
            few = np.isfinite(mean).sum() < 5
            ax.plot(grid, mean, color=color, linewidth=1.6, label=label, marker="o" if few else None, ms=3)
            band = np.isfinite(std)
            if band.any():
                ax.fill_between(
                    grid[band], (mean - std)[band], (mean + std)[band], color=color, alpha=0.2, linewidth=0
                )
            drawn = True
        ax.set_xlim(0, x_max * 1.03 if x_max > 0 else 1.0)  # every panel on one x range, from the start
        ax.set_title(PANEL_TITLES.get(metric, metric), fontsize=10)
        ax.set_xlabel(X_LABELS[x], fontsize=9)
        ax.set_ylabel(Y_LABELS.get(metric, ""), fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if not drawn:
            reason = "no validation rows" if metric == VALIDATION_SR else "no finished training episode"
            ax.text(0.5, 0.5, reason, ha="center", va="center", transform=ax.transAxes, color="0.4")
        low, high = ax.get_ylim()
        if metric in ("metrics/CR", VALIDATION_SR):
            ax.set_ylim(min(low, -0.05), max(high, 1.05))
        elif drawn and high - low < 0.1 * max(abs(low), abs(high)):  # near-equal values: no magnified noise
            middle, half = (low + high) / 2, 0.05 * max(abs(low), abs(high))
            ax.set_ylim(middle - half, middle + half)
    for ax in list(axes.flat)[len(PANELS) :]:
        ax.set_visible(False)
    handles, labels = [], []
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    bottom = (0.3 * legend_rows + 0.25) / height if labels else 0.0
    if labels:
        fig.legend(handles, labels, loc="lower center", ncol=legend_columns, fontsize=9, frameon=False)
    fig.suptitle(f"Learning curves: mean ± 1 std over seeds, against {X_LABELS[x]}", fontsize=11)
    fig.tight_layout(rect=(0, bottom, 1, 0.97))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def manner_curves(group: Group) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(env-step grid, mean share over seeds per manner and for partner_standing) of a group's training
    collisions by manner; an empty grid when no run logged them (runs from before the manners)."""
    names = (*(MANNER_METRIC.format(m) for m in COLLISION_MANNERS), PARTNER_STANDING)
    computed = {name: group_curve(group, name, "steps") for name in names}
    grid = computed[names[0]][0]
    if not len(grid):
        return grid, {}
    means = {name.split("/", 1)[1]: np.interp(grid, c[0], c[1]) for name, c in computed.items() if c[3]}
    return grid, means


def plot_collision_manners(groups: list[Group], out: Path) -> Path | None:
    """One panel per group: its training collisions by manner stacked against env steps (mean over seeds),
    the part whose car hit stood dashed over them; returns the PNG, or None when no group logged manners."""
    curves = [(group, *manner_curves(group)) for group in groups]
    curves = [c for c in curves if len(c[1])]
    if not curves:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(len(curves), 4)
    rows = math.ceil(len(curves) / columns)
    width, height = max(4.6 * columns, 9.2), 3.4 * rows + 1.2  # room for the title and legend over one panel
    fig, axes = plt.subplots(rows, columns, figsize=(width, height), squeeze=False)
    for ax, (group, grid, means) in zip(axes.flat, curves, strict=False):
        ax.stackplot(
            grid,
            [means[m] for m in COLLISION_MANNERS],
            labels=COLLISION_MANNERS,
            colors=[MANNER_COLORS[m] for m in COLLISION_MANNERS],
            alpha=0.8,
        )
        ax.plot(grid, means["partner_standing"], "k--", linewidth=1.2, label="the car hit stood")
        ax.set_title(textwrap.fill(f"{group.label} (n={len(group.runs)})", 60), fontsize=9)
        ax.set_xlabel(X_LABELS["steps"], fontsize=9)
        ax.set_ylabel("fraction of episodes", fontsize=9)
        ax.set_xlim(0, float(grid[-1]) * 1.03 if grid[-1] > 0 else 1.0)
        ax.set_ylim(0, max(0.1, float(np.nanmax(sum(means[m] for m in COLLISION_MANNERS))) * 1.1))
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(curves) :]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9, frameon=False)
    fig.suptitle("Training episodes ended by a vehicle collision, by manner (last 100 episodes)", fontsize=11)
    fig.tight_layout(rect=(0, 0.5 / height, 1, 0.96))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
