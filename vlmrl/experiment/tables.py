"""What a suite prints: its grid with each run's status (--dry-run) and the results at the end."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlmrl.experiment.plan import Plan
from vlmrl.experiment.runfiles import RunStatus
from vlmrl.experiment.suites import TRAIN_MAP


def format_summary(summary: dict[str, Any] | None) -> str:
    """A run's test summary in one short line: `SR 0.8 RC 0.95 CS 0.1 AS 5.2` (empty without one)."""
    if not summary:
        return ""
    parts = []
    for key in ("SR", "RC", "CS", "AS"):
        value = summary.get(key)
        parts.append(f"{key} {'-' if value is None else f'{value:.3g}'}")
    return " ".join(parts)


def print_results(current: dict[str, RunStatus]) -> None:
    """One line per run: state, steps, training wall time and the test summary."""
    width = max(len("run"), *(len(name) for name in current))
    print(f"{'run':<{width}}  {'state':<11} {'steps':>8} {'train_min':>9}  test (SR RC CS AS)")
    for name, status in current.items():
        steps = "-" if status.steps is None else str(status.steps)
        minutes = f"{status.minutes:.1f}" if status.minutes is not None else "-"
        print(
            f"{name:<{width}}  {status.state:<11} {steps:>8} {minutes:>9}  {format_summary(status.summary)}"
        )


def print_plan(plan: Plan, current: dict[str, RunStatus], workers: str) -> None:
    """The grid as --dry-run shows it: one line per run (name, row, config, seed, budget, status, overrides)."""
    suite = plan.suite_def
    exists = "existing suite" if plan.manifest_path.is_file() else "new"
    print(f"suite {plan.suite}: {suite.reproduces}")
    print(f"out: {plan.out} ({exists})")
    print(f"budget: {plan.budget.column()} per run; {plan.seeds} seed(s); {len(plan.runs)} runs, {workers}")
    maps = ", ".join("the run's own" if m == TRAIN_MAP else Path(m).stem for m in suite.eval_maps)
    routes = (
        "all 10 test routes"
        if suite.eval_routes is None
        else f"test routes {', '.join(map(str, suite.eval_routes))}"
    )
    limit = f", at most {suite.eval_max_steps} steps an episode" if suite.eval_max_steps else ""
    print(
        f"eval: best (else last) checkpoint on {routes}{limit}; maps: {maps}; "
        f"traffic: {', '.join(suite.eval_traffic)}; eval seeds: {', '.join(map(str, suite.eval_seeds))}"
    )
    rows = [("run", "row", "config", "seed", "budget", "status", "overrides")]
    for run in plan.runs:
        status = current[run.name].describe()
        overrides = " ".join(run.overrides) or "-"
        rows.append((run.name, run.paper, run.config, str(run.seed), plan.budget.column(), status, overrides))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        print(
            "  ".join(f"{cell:<{width}}" for cell, width in zip(row, widths, strict=False)) + "  " + row[-1]
        )
    for missing in plan.not_run:
        print(f"not run: {missing['paper']} ({missing['config']}): {missing['why']}")
