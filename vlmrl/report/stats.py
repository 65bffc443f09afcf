"""Interquartile mean (IQM) and 95% stratified-bootstrap confidence intervals over runs, with rliable.

With the 3 to 5 seeds that RL comparisons can afford, a mean ± std says little about how sure a
difference is (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021). rliable
gives the IQM (the mean of the middle 50 % of the run × task scores: robust to one outlying seed, less
noisy than the median) and a percentile bootstrap CI that resamples runs with replacement within each
task (stratified: every resample keeps each task's number of runs). Here a run's score on a task is its
SR (or RC) on one map × traffic density of its eval.json `summary`, the tasks being the cells that every
run of the method was evaluated on.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.report.runs import Group

IQM_METRICS = ("SR", "RC")
CONFIDENCE = 0.95
DEFAULT_REPS = 5000
SEED = 0  # the bootstrap's seed: the same runs give the same intervals


def check_rliable() -> None:
    """UserError naming the extra to install when rliable (or its arch dependency) cannot be imported."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import rliable.library  # noqa: F401
            import rliable.metrics  # noqa: F401
    except Exception as exc:  # ImportError, or an arch/pandas mismatch failing at import
        raise UserError(
            f"the report's IQM needs rliable, which does not import ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}): pip install -e '.[report]'"
        ) from None


@dataclass(frozen=True)
class Interval:
    """One method's IQM of a metric, its CI, and the score matrix's shape (runs × tasks)."""

    iqm: float
    low: float
    high: float
    mean: float
    runs: int
    tasks: int


def score_matrix(group: Group, metric: str) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """(runs × tasks) scores of a group's evaluated runs on the map × density cells they all share."""
    rows: list[dict[tuple[str, str], float]] = []
    for run in group.runs:
        if run.evaluation is None:
            continue
        cells = {}
        for row in run.evaluation.get("summary", []):
            value = row.get(metric)
            if isinstance(value, int | float) and math.isfinite(value):
                cells[(str(row.get("map")), str(row.get("traffic")))] = float(value)
        if cells:
            rows.append(cells)
    if not rows:
        return np.zeros((0, 0)), []
    shared = [task for task in rows[0] if all(task in r for r in rows[1:])]
    return np.array([[r[task] for task in shared] for r in rows], dtype=np.float64), shared


def iqm_interval(scores: np.ndarray, reps: int = DEFAULT_REPS, seed: int = SEED) -> Interval:
    """rliable's IQM and its stratified-bootstrap percentile CI for a (runs × tasks) matrix."""
    from rliable import library, metrics

    runs, tasks = scores.shape
    if runs == 0 or tasks == 0:
        return Interval(math.nan, math.nan, math.nan, math.nan, runs, tasks)
    # rliable 1.2's StratifiedBootstrap draws its resamples from numpy's global generator (its
    # `update_indices` calls np.random.choice), whatever random_state says: seed that one, then restore it.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # arch's note on RandomState, which rliable passes
            points, intervals = library.get_interval_estimates(
                {"method": scores},
                lambda x: np.array([metrics.aggregate_iqm(x)]),
                reps=reps,
                confidence_interval_size=CONFIDENCE,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(saved)
    low, high = (float(v) for v in np.asarray(intervals["method"]).reshape(2))
    return Interval(float(points["method"][0]), low, high, float(np.mean(scores)), runs, tasks)


def iqm_rows(groups: list[Group], reps: int = DEFAULT_REPS) -> list[dict[str, Any]]:
    """Per group: runs, tasks and, per metric in IQM_METRICS, the IQM, CI and plain mean."""
    out = []
    for group in groups:
        row: dict[str, Any] = {"method": group.label, "config": group.name}
        for metric in IQM_METRICS:
            scores, tasks = score_matrix(group, metric)
            interval = iqm_interval(scores, reps)
            row[metric] = interval
            row.setdefault("tasks", [f"{m}/{t}" for m, t in tasks])
        out.append(row)
    return out
