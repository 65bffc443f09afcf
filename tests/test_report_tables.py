"""The report's arithmetic on hand-made values: mean ± std and the bold best, grouping of runs by method
and differing config keys, the learning-curve alignment over seeds, and rliable's IQM with its CI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as scipy_stats

from vlmrl.config import load_config
from vlmrl.core.collision_manner import COLLISION_MANNERS
from vlmrl.report import stats
from vlmrl.report.curves import group_curve, manner_curves, plot_collision_manners
from vlmrl.report.runs import Group, Run, group_runs
from vlmrl.report.tables import Metric, Row, Table, best_rows, fmt, markdown, mean_std


def run(config: str, seed: int = 0, *overrides: str, progress=None, evaluation=None) -> Run:
    return Run(
        Path(f"/runs/{config}-{seed}"),
        load_config(config, [f"seed={seed}", *overrides]),
        progress=progress,
        evaluation=evaluation,
    )


def test_format_and_mean_std():
    assert [fmt(v) for v in (1780.4, 17.44, 4.4, 0.683, 0.0213, 0.00042, 0.0, math.nan)] == [
        "1780",
        "17.4",
        "4.40",
        "0.683",
        "0.0213",
        "4.2e-04",
        "0",
        "–",
    ]
    mean, std, n = mean_std([1.0, 2.0, math.nan, 3.0])
    assert (mean, n) == (2.0, 3) and std == pytest.approx(1.0)  # sample std, NaN left out
    assert math.isnan(mean_std([5.0])[1]) and mean_std([])[2] == 0


def table(rows: list[Row], rank_within: int = 0) -> Table:
    metrics = (Metric("SR", "SR", True), Metric("CS", "CS (km/h)", False), Metric("steps", "steps", None))
    return Table("t", "T", ("Method", "Map"), metrics, rows, rank_within=rank_within)


def test_best_is_per_direction_with_ties_and_not_when_all_equal():
    rows = [
        Row(("A", "m"), {"SR": [0.9, 0.8], "CS": [1.0], "steps": [5]}, 2),
        Row(("B", "m"), {"SR": [0.8], "CS": [0.5], "steps": [9]}, 1),
        Row(("C", "m"), {"SR": [0.8], "CS": [0.5], "steps": [9]}, 1),
    ]
    assert best_rows(table(rows)) == {"SR": {0}, "CS": {1, 2}}  # higher / lower is better, ties both
    same = [Row((m, "x"), {"SR": [0.5], "CS": [1.0]}, 1) for m in "AB"]
    assert best_rows(table(same)) == {"SR": set(), "CS": set()}
    text = markdown(table(rows))
    assert "| A | m | **0.850** ± 0.0707 | 1.00 (n=1) | 5.00 (n=1) |" in text
    assert "| B | m | 0.800 | **0.500** | 9.00 |" in text
    assert "SR ↑ | CS (km/h) ↓ | steps |" in text


def test_best_within_cells_compares_only_rows_of_one_cell():
    rows = [
        Row(("A", "empty"), {"SR": [0.9]}, 1),
        Row(("B", "empty"), {"SR": [0.5]}, 1),
        Row(("A", "dense"), {"SR": [0.1]}, 1),
        Row(("B", "dense"), {"SR": [0.3]}, 1),
    ]
    assert best_rows(table(rows, rank_within=1))["SR"] == {0, 3}


def test_runs_group_by_name_and_split_on_differing_keys():
    runs = [
        run("vlm_rl", 1),
        run("chen_sac", 0),
        run("vlm_rl", 0),
        run("chatscene_ppo", 0),
        run("vlm_rl_clip_b32", 0),
        run("chen_sac", 1, "algo.sac.learning_rate=0.001", "train.log_every=5"),
    ]
    groups = group_runs(runs)
    assert [(g.label, g.seeds) for g in groups] == [
        ("VLM-RL", [0, 1]),
        ("Chen-SAC [algo.sac.learning_rate=0.0005]", [0]),
        ("Chen-SAC [algo.sac.learning_rate=0.001]", [1]),  # log_every is bookkeeping: not a split
        ("ChatScene-PPO", [0]),
        ("VLM-RL (vlm_rl_clip_b32)", [0]),
    ]
    assert groups[0].needs_vlm and not groups[1].needs_vlm
    assert groups[1].slug == "Chen-SAC_algo_sac_learning_rate_0_0005"


def progress(steps, values, minutes_per_step=0.01) -> dict[str, np.ndarray]:
    steps = np.asarray(steps, dtype=float)
    return {
        "time/total_timesteps": steps,
        "time/elapsed_s": steps * minutes_per_step * 60,
        "metrics/AS": np.asarray(values, dtype=float),
    }


def test_curves_align_seeds_without_extrapolating():
    a = run("vlm_rl", 0, progress=progress([100, 200, 300], [1.0, 2.0, 3.0]))
    b = run("vlm_rl", 1, progress=progress([150, 250], [np.nan, 4.0]))  # first row: no episode yet
    group = Group("VLM-RL", "vlm_rl", "vlm_rl", True, runs=[a, b])
    grid, mean, std, n = group_curve(group, "metrics/AS", "steps")
    assert n == 2 and grid.tolist() == [100, 200, 250, 300]
    assert mean.tolist() == pytest.approx([1.0, 2.0, (2.5 + 4.0) / 2, 3.0])  # b only covers step 250
    assert np.isnan(std[[0, 1, 3]]).all() and std[2] == pytest.approx(np.std([2.5, 4.0], ddof=1))
    grid, mean, _, _ = group_curve(group, "metrics/AS", "minutes")
    assert grid.tolist() == pytest.approx([1.0, 2.0, 2.5, 3.0])
    assert group_curve(group, "validation/SR", "steps")[3] == 0


def test_collisions_by_manner_average_over_seeds_and_are_drawn_only_where_logged(tmp_path):
    import matplotlib.image

    def manners(steps, angle, standing):
        logged = progress(steps, [5.0] * len(steps))
        for manner in COLLISION_MANNERS:
            logged[f"collided_by/{manner}"] = np.zeros(len(steps))
        logged["collided_by/angle"] = np.asarray(angle, dtype=float)
        logged["collided_by/partner_standing"] = np.asarray(standing, dtype=float)
        return logged

    a = run("vlm_rl", 0, progress=manners([100, 200], [np.nan, 0.2], [np.nan, 0.1]))
    b = run("vlm_rl", 1, progress=manners([100, 200], [0.1, 0.4], [0.0, 0.3]))
    group = Group("VLM-RL", "vlm_rl", "vlm_rl", True, runs=[a, b])
    grid, means = manner_curves(group)
    assert grid.tolist() == [100, 200]
    assert means["angle"].tolist() == pytest.approx([0.1, 0.3])  # a has no finished episode at step 100
    assert means["partner_standing"].tolist() == pytest.approx([0.0, 0.2])
    assert means["rear_end"].tolist() == [0.0, 0.0]

    older = Group(
        "Chen-SAC", "chen_sac", "chen_sac", False, runs=[run("chen_sac", progress=progress([1], [1]))]
    )
    assert not len(manner_curves(older)[0]) and plot_collision_manners([older], tmp_path / "none.png") is None
    png = plot_collision_manners([group, older], tmp_path / "manners.png")
    assert png is not None and matplotlib.image.imread(png).shape[1] > 400


def test_iqm_and_its_bootstrap_interval():
    scores = np.array([[0.0, 0.2], [0.4, 0.6], [0.8, 1.0], [0.1, 0.9]])
    first = stats.iqm_interval(scores, reps=1000)
    assert first.iqm == pytest.approx(scipy_stats.trim_mean(scores, 0.25, axis=None))
    assert first.low <= first.iqm <= first.high and first.high - first.low > 0.1
    assert (first.runs, first.tasks, first.mean) == (4, 2, pytest.approx(scores.mean()))
    np.random.seed(123)
    assert stats.iqm_interval(scores, reps=1000) == first  # a fixed seed: the same interval, whatever
    assert np.random.randint(1 << 30) == np.random.RandomState(123).randint(1 << 30)  # global state kept
    point = stats.iqm_interval(scores[:1], reps=200)
    assert point.low == point.iqm == point.high == pytest.approx(0.1)
    assert math.isnan(stats.iqm_interval(np.zeros((0, 0))).iqm)


def test_score_matrix_keeps_the_tasks_every_run_has():
    def evaluation(cells):
        return {"summary": [{"map": "m", "traffic": t, "SR": v} for t, v in cells.items()]}

    runs = [
        run("vlm_rl", 0, evaluation=evaluation({"empty": 1.0, "dense": 0.5})),
        run("vlm_rl", 1, evaluation=evaluation({"dense": 0.25, "regular": 0.0})),
        run("vlm_rl", 2),  # not evaluated: left out
    ]
    group = Group("VLM-RL", "vlm_rl", "vlm_rl", True, runs=runs)
    scores, tasks = stats.score_matrix(group, "SR")
    assert tasks == [("m", "dense")] and scores.tolist() == [[0.5], [0.25]]
