"""The paper's Tables 1-2 for a set of runs: per method, mean ± std over seeds, the best in bold.

Training metrics (Table 1) are each run's last logged value of `metrics/<M>` in progress.csv, itself a
moving average over the run's last `train.metrics_window` finished episodes; test metrics (Table 2) are
the `overall` row of the run's eval/eval.json, and the per map × density rows of its `summary`. Each
table is written as Markdown (units in the headers, ↑/↓ for the better direction) and as CSV
(`<key>_mean`, `<key>_std`, `<key>_n` per metric, no formatting).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.report.runs import Group, Run


@dataclass(frozen=True)
class Metric:
    """A table column: key, header (with its unit), whether higher is better (None: not ranked)."""

    key: str
    header: str
    higher_is_better: bool | None
    count: bool = False  # a whole number per run (steps, episodes): its mean is printed without decimals

    @property
    def title(self) -> str:
        """Column header with its unit and an arrow for the better direction."""
        arrow = {True: " ↑", False: " ↓", None: ""}[self.higher_is_better]
        return f"{self.header}{arrow}"


# Table 1: in training, RC counts routes completed per episode (chained routes: it can exceed 1).
TRAIN_METRICS = (
    Metric("AS", "AS (km/h)", True),
    Metric("RC", "RC (routes)", True),
    Metric("TD", "TD (m)", True),
    Metric("CS", "CS (km/h)", False),
    Metric("CR", "CR", False),
    Metric("ICT", "ICT (steps)", True),
    Metric("DCF", "DCF (1/km)", False),
    Metric("TCF", "TCF (1/1k steps)", False),
)
TRAIN_EXTRA = (
    Metric("steps", "env steps", None, count=True),
    Metric("minutes", "wall-clock (min)", None),
    Metric("episodes", "episodes", None, count=True),
)
# Table 2: at test, RC is the fraction of the one route (clipped at 1) and TD the metres of a pass.
TEST_METRICS = (
    Metric("SR", "SR", True),
    Metric("RC", "RC", True),
    Metric("TD", "TD (m)", True),
    Metric("AS", "AS (km/h)", True),
    Metric("CS", "CS (km/h)", False),
    Metric("CR", "CR", False),
    Metric("ICT", "ICT (steps)", True),
    Metric("DCF", "DCF (1/km)", False),
    Metric("TCF", "TCF (1/1k steps)", False),
    Metric("DS", "DS", True),
    Metric("strict_success_rate", "strict SR", True),
)
TEST_EXTRA = (Metric("episodes", "episodes", None, count=True),)


@dataclass
class Row:
    """One table row: its text columns, per metric the values of its runs, and how many runs it has."""

    keys: tuple[str, ...]
    cells: dict[str, list[float]]
    runs: int


@dataclass
class Table:
    """Rows of a group's (or a group and cell's) values; `rank_within` = k ranks rows only against rows
    that share their key columns 1..k (e.g. map and density), 0 against every row."""

    name: str
    title: str
    key_headers: tuple[str, ...]
    metrics: tuple[Metric, ...]
    rows: list[Row]
    note: str = ""
    rank_within: int = 0


def _finite(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, sample std with ddof 1 (NaN for one value), n) over the finite values; NaNs if none."""
    finite = _finite(values)
    if not finite:
        return math.nan, math.nan, 0
    mean = float(np.mean(finite))
    std = float(np.std(finite, ddof=1)) if len(finite) > 1 else math.nan
    return mean, std, len(finite)


def last_finite(column: np.ndarray | None) -> float:
    """The last finite value of a progress column (NaN if none)."""
    if column is None:
        return math.nan
    finite = np.flatnonzero(np.isfinite(column))
    return float(column[finite[-1]]) if len(finite) else math.nan


def training_values(run: Run) -> dict[str, float]:
    """Table 1's values for one run: each metric's last logged value, plus steps, minutes, episodes."""
    progress = run.progress or {}
    values = {m.key: last_finite(progress.get(f"metrics/{m.key}")) for m in TRAIN_METRICS}
    values["steps"] = last_finite(progress.get("time/total_timesteps"))
    elapsed = last_finite(progress.get("time/elapsed_s"))
    values["minutes"] = elapsed / 60.0 if math.isfinite(elapsed) else math.nan
    values["episodes"] = last_finite(progress.get("metrics/episodes"))
    return values


def _number(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else math.nan


def eval_values(row: dict[str, Any] | None) -> dict[str, float]:
    """Table 2's values from one summary row of eval.json (NaN where a value is null or missing)."""
    row = row or {}
    return {m.key: _number(row.get(m.key)) for m in (*TEST_METRICS, *TEST_EXTRA)}


def _collect(runs: list[Run], pick: Callable[[Run], dict[str, float] | None]) -> dict[str, list[float]]:
    cells: dict[str, list[float]] = {}
    for run in runs:
        values = pick(run)
        if values is None:
            continue
        for key, value in values.items():
            cells.setdefault(key, []).append(value)
    return cells


def training_table(groups: list[Group]) -> Table:
    """Table 1: each method's training metrics at the end of training, mean ± std over seeds."""
    rows = [
        Row(
            (g.label, g.name, str(len(g.runs)), _seeds(g.runs)),
            _collect(g.runs, training_values),
            len(g.runs),
        )
        for g in groups
    ]
    return Table(
        name="training",
        title="Training: metrics at the end of training (cf. the paper's Table 1)",
        key_headers=("Method", "Config", "Runs", "Seeds"),
        metrics=(*TRAIN_METRICS, *TRAIN_EXTRA),
        rows=rows,
        note="Each run's last logged value in progress.csv (a moving average over its last "
        "`train.metrics_window` finished episodes); mean ± sample std over the runs (seeds). "
        "RC counts routes completed per episode. `–`: no finished training episode.",
    )


def eval_table(groups: list[Group]) -> Table:
    """Table 2: each method's test-route metrics from eval.json, mean ± std over seeds."""
    rows = []
    for g in groups:
        evaluated = [r for r in g.runs if r.evaluation is not None]
        cells = _collect(evaluated, lambda r: eval_values(r.evaluation.get("overall")))  # type: ignore[union-attr]
        rows.append(Row((g.label, g.name, str(len(evaluated)), _seeds(evaluated)), cells, len(evaluated)))
    return Table(
        name="test",
        title="Test: evaluation on the fixed test routes (cf. the paper's Table 2)",
        key_headers=("Method", "Config", "Runs", "Seeds"),
        metrics=(*TEST_METRICS, *TEST_EXTRA),
        rows=rows,
        note="The `overall` row of each run's eval/eval.json (every map, density and route evaluated); "
        "mean ± sample std over the runs (seeds). RC is the fraction of a route (clipped at 1), TD the "
        "metres driven over one pass of the routes. `–`: no eval.json, or no value (e.g. ICT without a "
        "collision).",
    )


def eval_by_traffic_table(groups: list[Group]) -> Table:
    """Table 2 per map and density (the paper's Table 5 layout), the best in bold within each cell."""
    cells: dict[tuple[str, str], list[tuple[Group, dict[str, list[float]], list[Run]]]] = {}
    for g in groups:
        per_cell: dict[tuple[str, str], tuple[dict[str, list[float]], list[Run]]] = {}
        for run in g.runs:
            for row in (run.evaluation or {}).get("summary", []):
                where = (str(row.get("map")), str(row.get("traffic")))
                values, seen = per_cell.setdefault(where, ({}, []))
                seen.append(run)
                for key, value in eval_values(row).items():
                    values.setdefault(key, []).append(value)
        for where, (values, seen) in per_cell.items():
            cells.setdefault(where, []).append((g, values, seen))
    rows = []
    for (map_name, traffic), entries in cells.items():
        for g, values, seen in entries:
            rows.append(Row((g.label, map_name, traffic, str(len(seen)), _seeds(seen)), values, len(seen)))
    return Table(
        name="test_by_traffic",
        title="Test per map and traffic density (cf. the paper's Table 5)",
        key_headers=("Method", "Map", "Traffic", "Runs", "Seeds"),
        metrics=(*TEST_METRICS, *TEST_EXTRA),
        rows=rows,
        note="The `summary` rows of each run's eval/eval.json; the best in bold among the methods "
        "evaluated on the same map and density.",
        rank_within=2,
    )


def _seeds(runs: list[Run]) -> str:
    return " ".join(str(r.seed) for r in runs)


def fmt(value: float) -> str:
    """About three significant digits, as the paper prints them; `–` for NaN."""
    if not math.isfinite(value):
        return "–"
    if value == 0:
        return "0"
    size = abs(value)
    if size >= 100:
        return f"{value:.0f}"
    if size >= 10:
        return f"{value:.1f}"
    if size >= 1:
        return f"{value:.2f}"
    return f"{value:#.3g}" if size >= 0.001 else f"{value:.1e}"


def best_rows(table: Table) -> dict[str, set[int]]:
    """Per ranked metric, the indices of the rows with the best mean: ties are all best, and nothing is
    best where fewer than 2 rows have a value or every row has the same."""
    best: dict[str, set[int]] = {}
    buckets: dict[tuple[str, ...], list[int]] = {}
    for index, row in enumerate(table.rows):
        buckets.setdefault(tuple(row.keys[1 : 1 + table.rank_within]), []).append(index)
    for metric in table.metrics:
        if metric.higher_is_better is None:
            continue
        chosen: set[int] = set()
        for indices in buckets.values():
            means = {i: mean_std(table.rows[i].cells.get(metric.key, []))[0] for i in indices}
            means = {i: m for i, m in means.items() if math.isfinite(m)}
            if len(means) < 2:
                continue
            target = max(means.values()) if metric.higher_is_better else min(means.values())
            tied = {i for i, m in means.items() if math.isclose(m, target, rel_tol=1e-9, abs_tol=1e-12)}
            if len(tied) < len(means):
                chosen |= tied
        best[metric.key] = chosen
    return best


def markdown(table: Table) -> str:
    """The table as GitHub Markdown: `mean ± std`, the best mean per column in bold, `(n=k)` where only
    k of the row's runs have a value."""
    best = best_rows(table)
    headers = [*table.key_headers, *(m.title for m in table.metrics)]
    lines = [
        f"### {table.title}",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "|".join(["---"] * len(table.key_headers) + ["---:"] * len(table.metrics)) + "|",
    ]
    for index, row in enumerate(table.rows):
        shown = []
        for metric in table.metrics:
            mean, std, n = mean_std(row.cells.get(metric.key, []))
            text = f"{mean:.0f}" if metric.count and math.isfinite(mean) else fmt(mean)
            if index in best.get(metric.key, set()):
                text = f"**{text}**"
            if math.isfinite(std):
                text += f" ± {fmt(std)}"
            if 0 < n < row.runs:
                text += f" (n={n})"
            shown.append(text)
        lines.append("| " + " | ".join([*(k.replace("|", "\\|") for k in row.keys), *shown]) + " |")
    if table.note:
        lines += ["", table.note]
    return "\n".join(lines) + "\n"


def csv_rows(table: Table) -> list[list[str]]:
    """Header then one row per table row: key columns, then mean, std, n per metric (empty for NaN)."""
    header = [h.lower() for h in table.key_headers]
    for metric in table.metrics:
        header += [f"{metric.key}_mean", f"{metric.key}_std", f"{metric.key}_n"]
    out = [header]
    for row in table.rows:
        values = list(row.keys)
        for metric in table.metrics:
            mean, std, n = mean_std(row.cells.get(metric.key, []))
            values += [csv_number(mean), csv_number(std), str(n)]
        out.append(values)
    return out


def csv_number(value: float) -> str:
    """A number for CSV: 6 significant digits, empty for NaN."""
    return f"{value:.6g}" if math.isfinite(value) else ""


def write_table(table: Table, out_dir: Path) -> tuple[Path, Path]:
    """`<name>.md` and `<name>.csv` in out_dir."""
    md_path, csv_path = out_dir / f"{table.name}.md", out_dir / f"{table.name}.csv"
    md_path.write_text(markdown(table))
    with open(csv_path, "w", newline="") as handle:
        csv.writer(handle).writerows(csv_rows(table))
    return md_path, csv_path


def runs_csv(groups: list[Group], path: Path) -> Path:
    """One row per run: its method, seed, folder, training values and overall test values."""
    header = ["method", "config", "seed", "run_dir", "eval_json"]
    header += [f"train_{m.key}" for m in (*TRAIN_METRICS, *TRAIN_EXTRA)]
    header += [f"test_{m.key}" for m in (*TEST_METRICS, *TEST_EXTRA)]
    rows = [header]
    for g in groups:
        for run in g.runs:
            train = training_values(run)
            test = eval_values(run.evaluation.get("overall") if run.evaluation else None)
            row = [
                g.label,
                g.name,
                str(run.seed),
                str(run.path),
                str(run.eval_path) if run.evaluation else "",
            ]
            row += [csv_number(train[m.key]) for m in (*TRAIN_METRICS, *TRAIN_EXTRA)]
            row += [csv_number(test[m.key]) for m in (*TEST_METRICS, *TEST_EXTRA)]
            rows.append(row)
    with open(path, "w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    return path
