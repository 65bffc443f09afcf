"""`vlmrl report`: check every input first, then write tables, statistics, figures and index.md.

`prepare(...)` does every check that can fail on bad input (paths, configs, eval.json files, the output
folder, rliable, the trace episodes and their checkpoints) and writes nothing; `write(plan)` then
produces the report. See docs/reports.md for what each output is.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlmrl.core.errors import UserError
from vlmrl.core.files import check_output_dir
from vlmrl.report import curves, stats, tables, traces
from vlmrl.report.runs import Group, Run, find_runs, group_runs, load_run

INDEX_FILE = "index.md"
TRACES_DIR = "traces"
MANNERS_PNG = "collisions_by_manner.png"


@dataclass
class Plan:
    """Everything a report needs, checked: the groups of runs, the output folder and the options."""

    inputs: list[str]
    out: Path
    groups: list[Group]
    trace_requests: list[traces.TraceRequest]
    reps: int
    notes: list[str] = field(default_factory=list)
    progress: bool = True


def check_output(out: Path, force: bool) -> Path:
    """UserError unless `out` is a folder that can be created or written and holds nothing (or --force)."""
    check_output_dir(out, "-o")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise UserError(
            f"-o {out} already has files: pass --force to write over them, or choose another folder"
        )
    return out


def prepare(
    inputs: list[str],
    out: Path,
    *,
    force: bool = False,
    traces_per_method: int = 1,
    trace_routes: list[int] | None = None,
    trace_max_steps: int | None = None,
    reps: int = stats.DEFAULT_REPS,
    progress: bool = True,
) -> Plan:
    """Every check, nothing written: UserError (one line) for the first problem found."""
    if traces_per_method < 0:
        raise UserError(f"--traces must be 0 or more, got {traces_per_method}")
    if trace_max_steps is not None and trace_max_steps < 1:
        raise UserError(f"--trace-max-steps must be at least 1, got {trace_max_steps}")
    if reps < 100:
        raise UserError(f"--bootstrap-reps must be at least 100, got {reps}")
    if trace_routes is not None and len(set(trace_routes)) != len(trace_routes):
        raise UserError(f"--trace-routes lists a route twice: {' '.join(map(str, trace_routes))}")
    paths = find_runs(inputs)
    out = check_output(out, force)
    resolved_out = out.resolve()
    for path in paths:
        if resolved_out == path or path in resolved_out.parents:
            raise UserError(f"-o {out} is inside the run folder {path}: write the report elsewhere")
    stats.check_rliable()
    runs = [load_run(path) for path in paths]
    groups = group_runs(runs)
    per_method = traces_per_method if trace_routes is None or traces_per_method == 0 else len(trace_routes)
    requests, notes = traces.plan_traces(groups, per_method, trace_routes, trace_max_steps)
    notes = _input_notes(groups) + notes
    return Plan(list(map(str, inputs)), out, groups, requests, reps, notes, progress)


def _input_notes(groups: list[Group]) -> list[str]:
    notes = []
    for group in groups:
        for run in group.runs:
            if run.progress is None:
                notes.append(f"{group.label}, seed {run.seed}: no progress.csv rows ({run.path})")
            if run.evaluation is None:
                notes.append(
                    f"{group.label}, seed {run.seed}: no eval/eval.json, left out of the test tables and IQM "
                    f"(run `vlmrl eval {run.path}`)"
                )
        seeds = group.seeds
        if len(set(seeds)) < len(seeds):
            notes.append(
                f"{group.label}: runs share a seed ({' '.join(map(str, seeds))}): repeats are not independent"
            )
        if len(group.runs) == 1:
            notes.append(f"{group.label}: one run, so no std, and its bootstrap CI is a point")
        elif len(group.runs) < 3:
            notes.append(
                f"{group.label}: {len(group.runs)} runs: a bootstrap CI over fewer than 3 runs says little"
            )
    settings: dict[str, list[str]] = {}
    for group in groups:
        for run in group.runs:
            if run.evaluation is not None:
                shown = {k: v for k, v in run.evaluation.get("settings", {}).items() if k != "world"}
                settings.setdefault(json.dumps(shown, sort_keys=True), []).append(
                    f"{group.label} seed {run.seed}"
                )
    if len(settings) > 1:
        kinds = "; ".join(f"{', '.join(who)}: {key}" for key, who in settings.items())
        notes.append(
            f"the runs were evaluated with different settings, so test values are not comparable: {kinds}"
        )
    return notes


def _say(plan: Plan, text: str) -> None:
    if plan.progress:
        print(f"vlmrl report: {text}", file=sys.stderr)


def write(plan: Plan) -> dict[str, Any]:
    """Write the report; returns what was written, by kind (paths relative to the output folder)."""
    out = plan.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create -o {out}: {exc.strerror}") from None
    written: dict[str, Any] = {"tables": [], "figures": [], "traces": []}
    table_list = [
        tables.training_table(plan.groups),
        tables.eval_table(plan.groups),
        tables.eval_by_traffic_table(plan.groups),
    ]
    for table in table_list:
        md_path, csv_path = tables.write_table(table, out)
        written["tables"].append((table, md_path.name, csv_path.name))
    tables.runs_csv(plan.groups, out / "runs.csv")
    _say(
        plan, f"{len(plan.groups)} method(s), {sum(len(g.runs) for g in plan.groups)} run(s): tables written"
    )

    iqm = stats.iqm_rows(plan.groups, plan.reps)
    iqm_md, iqm_csv = write_iqm(iqm, out)
    iqm_png = plot_iqm(iqm, out / "iqm.png")
    _say(plan, f"IQM and {stats.CONFIDENCE:.0%} bootstrap CIs ({plan.reps} resamples) written")

    for x in ("steps", "minutes"):
        path = curves.plot_learning_curves(plan.groups, x, out / f"curves_{x}.png")
        written["figures"].append(path.name)
    manners = curves.plot_collision_manners(plan.groups, out / MANNERS_PNG)
    written["manners"] = manners.name if manners else None
    _say(plan, "learning curves written")

    runner = traces.TraceRunner()
    for request in plan.trace_requests:
        _say(
            plan,
            f"rerunning {request.group.label} seed {request.run.seed} on test route {request.route['index']}",
        )
        trace = runner.run(request)
        png = traces.plot_trace(trace, out / TRACES_DIR / f"{request.stem}.png")
        values = traces.write_trace_csv(trace, out / TRACES_DIR / f"{request.stem}.csv")
        written["traces"].append((trace, png.relative_to(out).as_posix(), values.relative_to(out).as_posix()))
    index = write_index(plan, written, (iqm, iqm_md, iqm_csv, iqm_png))
    written["index"] = index
    return written


# -- IQM outputs -----------------------------------------------------------------------------------------


def _ci_text(interval: stats.Interval) -> str:
    if not math.isfinite(interval.iqm):
        return "–"
    return f"{tables.fmt(interval.iqm)} [{tables.fmt(interval.low)}, {tables.fmt(interval.high)}]"


def write_iqm(rows: list[dict[str, Any]], out: Path) -> tuple[str, str]:
    """The IQM table (Markdown and CSV names); its rows come from `stats`."""
    headers = ["Method", "Config", "Runs", "Tasks"]
    for metric in stats.IQM_METRICS:
        headers += [f"{metric} IQM [95% CI]", f"{metric} mean"]
    lines = [
        "### Interquartile mean and 95% stratified bootstrap CIs over runs (rliable)",
        "",
        "| " + " | ".join(headers) + " |",
        "|" + "|".join(["---", "---", "---:", "---"] + ["---:"] * (2 * len(stats.IQM_METRICS))) + "|",
    ]
    csv_rows = [["method", "config", "runs", "tasks"]]
    for metric in stats.IQM_METRICS:
        csv_rows[0] += [f"{metric}_iqm", f"{metric}_ci_low", f"{metric}_ci_high", f"{metric}_mean"]
    for row in rows:
        first = row[stats.IQM_METRICS[0]]
        cells = [row["method"], row["config"], str(first.runs), " ".join(row["tasks"]) or "–"]
        record = [row["method"], row["config"], str(first.runs), " ".join(row["tasks"])]
        for metric in stats.IQM_METRICS:
            interval = row[metric]
            cells += [_ci_text(interval), tables.fmt(interval.mean)]
            record += [
                tables.csv_number(v) for v in (interval.iqm, interval.low, interval.high, interval.mean)
            ]
        lines.append("| " + " | ".join(cells) + " |")
        csv_rows.append(record)
    lines += [
        "",
        "A run's score on a task is its SR (or RC) on one map × traffic density of its eval.json; IQM is "
        "the mean of the middle 50 % of the runs × tasks scores, the CI the 2.5-97.5 percentiles of the "
        "IQM over bootstrap resamples of the runs within each task (rliable `get_interval_estimates`, "
        "random state 0). With one run the interval is a point.",
    ]
    (out / "iqm.md").write_text("\n".join(lines) + "\n")
    with open(out / "iqm.csv", "w", newline="") as handle:
        csv.writer(handle).writerows(csv_rows)
    return "iqm.md", "iqm.csv"


def plot_iqm(rows: list[dict[str, Any]], path: Path) -> str:
    """One panel per metric: each method's IQM (dot) and 95% CI (bar), like rliable's interval plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    count = max(len(rows), 1)
    fig, axes = plt.subplots(
        1,
        len(stats.IQM_METRICS),
        figsize=(4.2 * len(stats.IQM_METRICS) + 1.6, 0.45 * count + 1.3),
        squeeze=False,
    )
    cmap = plt.get_cmap("tab10" if len(rows) <= 10 else "tab20")
    colors = [cmap(i) for i in range(cmap.N)]
    labels = [row["method"] for row in rows]
    for ax, metric in zip(axes[0], stats.IQM_METRICS, strict=True):
        for y, row in enumerate(rows):
            interval = row[metric]
            if not math.isfinite(interval.iqm):
                ax.text(0.5, y, "no eval", va="center", ha="center", fontsize=8, color="0.4")
                continue
            color = colors[y % len(colors)]
            span = max(interval.high - interval.low, 0.004)  # a point interval still shows
            left = interval.low - (span - (interval.high - interval.low)) / 2
            ax.barh(y, span, left=left, height=0.55, color=color, alpha=0.35)
            ax.plot([interval.iqm], [y], marker="|", markersize=14, color=color, markeredgewidth=2)
            text = f"{tables.fmt(interval.iqm)} [{tables.fmt(interval.low)}, {tables.fmt(interval.high)}]"
            right_side = interval.high < 0.6
            ax.text(
                interval.high + 0.02 if right_side else interval.low - 0.02,
                y,
                text,
                va="center",
                ha="left" if right_side else "right",
                fontsize=8,
            )
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels(labels if ax is axes[0][0] else [""] * len(rows), fontsize=9)
        ax.set_ylim(len(rows) - 0.5, -0.5)
        ax.set_xlim(-0.02, 1.02)
        ax.set_xlabel(f"{metric} (fraction), IQM and 95% CI", fontsize=9)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle("Interquartile mean over runs × tasks, 95% stratified bootstrap CI", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


# -- index.md ------------------------------------------------------------------------------------------


def _run_line(group: Group, run: Run, out: Path) -> str:
    link = Path(os.path.relpath(run.eval_path, out.resolve())).as_posix()
    evaluated = f"[eval.json]({link})" if run.evaluation is not None else "–"
    return f"| {group.label} | {group.name} | {run.config.reward.method} | {run.seed} | `{run.path}` | {evaluated} |"


def write_index(plan: Plan, written: dict[str, Any], iqm: tuple) -> Path:
    """index.md linking every table and figure, with Tables 1-2 and the IQM table inline."""
    _, iqm_md, iqm_csv, iqm_png = iqm
    runs = sum(len(g.runs) for g in plan.groups)
    lines = [
        "# Training report",
        "",
        f"{runs} run(s) of {len(plan.groups)} method(s), from: " + ", ".join(f"`{i}`" for i in plan.inputs),
        "",
        "## Runs",
        "",
        "| Method | Config | Reward method | Seed | Run folder | Test |",
        "|---|---|---|---:|---|---|",
        *(_run_line(g, r, plan.out) for g in plan.groups for r in g.runs),
        "",
        "All runs, one row each, with their training and test values: [runs.csv](runs.csv).",
        "",
        "## Tables",
        "",
    ]
    for table, md_name, csv_name in written["tables"]:
        lines.append(f"- [{table.title}]({md_name}) ([CSV]({csv_name}))")
    lines += [f"- [IQM and 95% bootstrap CIs of SR and RC]({iqm_md}) ([CSV]({iqm_csv}))", ""]
    for table, _, _ in written["tables"][:2]:
        lines += [tables.markdown(table), ""]
    lines += [(plan.out / iqm_md).read_text(), "", f"![IQM and 95% CIs]({iqm_png})", ""]
    lines += ["## Learning curves", ""]
    for name in written["figures"]:
        kind = "env steps" if "steps" in name else "wall-clock minutes"
        lines += [f"Against {kind}: [{name}]({name})", "", f"![learning curves against {kind}]({name})", ""]
    if written["manners"]:
        name = written["manners"]
        lines += [
            f"Training collisions by manner, against env steps: [{name}]({name})",
            "",
            f"![training collisions by manner]({name})",
            "",
        ]
    lines += ["## Reward traces", ""]
    if not written["traces"]:
        lines += ["None (`--traces 0`, or no run with a checkpoint).", ""]
    for trace, png, table in written["traces"]:
        request = trace.request
        lines += [
            f"### {request.group.label}, seed {request.run.seed}: test route {request.route['index']}, "
            f"{request.map}, {request.traffic} traffic",
            "",
            f"{traces.describe(trace)}. Per-step values: [{table}]({table}). Figure: [{png}]({png}).",
            "",
            f"![reward trace]({png})",
            "",
        ]
    if plan.notes:
        lines += ["## Notes", "", *(f"- {note}" for note in plan.notes), ""]
    path = plan.out / INDEX_FILE
    path.write_text("\n".join(lines))
    return path
