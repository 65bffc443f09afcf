"""One run brought as far as it goes: `vlmrl train` (afresh or `--resume`) to its budget, then `vlmrl eval`
of its best (else last) checkpoint. Every decision is read from the run's files, so it is safe to repeat;
it is also the body of a Ray task.

A minutes budget is the trainer's own `train.budget_minutes`, given to a fresh start with `--minutes`: the
trainer saves its training minutes with every checkpoint and counts on from them when resumed, so a
resumed attempt is just `vlmrl train --resume` and the run's config.yaml is not rewritten for it (only
the cpu profile's bf16 is dropped on a CPU without it, docs/reliability.md).
"""

from __future__ import annotations

import shutil
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

from vlmrl.experiment.plan import LOGS_DIR, Budget, RunSpec
from vlmrl.experiment.runfiles import RunPaths, RunRecord, RunStatus, run_status
from vlmrl.experiment.supervise import Attempt, StopFlag, supervise
from vlmrl.experiment.tables import format_summary

Echo = Callable[[str], None]


def echo_stderr(line: str) -> None:
    """Print one progress line of the suite to stderr."""
    print(line, file=sys.stderr, flush=True)


def execute_run(
    out: Path, run: RunSpec, budget: Budget, stop: StopFlag | None = None, echo: Echo | None = echo_stderr
) -> RunStatus:
    """Bring one run as far as it goes: train (fresh or resumed) to its budget, then evaluate it; its
    status after. Safe to repeat: every decision is read from the run's files. Also the body of a Ray task."""
    stop = stop or StopFlag()
    echo = echo or (lambda line: None)
    paths = RunPaths(out, run.name)
    (out / LOGS_DIR).mkdir(parents=True, exist_ok=True)
    status = run_status(out, run, budget)
    if status.state in ("pending", "interrupted") and not stop.level:
        attempt = _train(paths, run, budget, status, stop, echo)
        status = run_status(out, run, budget)
        if attempt.ended == "failed":
            echo(f"{run.name}: training failed ({attempt.error}); see {paths.log('train')}")
            return status
    if status.state == "trained" and not stop.level:
        which = "best" if (paths.run_dir / "best" / "model.zip").is_file() else "last"
        echo(f"{run.name}: evaluating its {which} checkpoint")
        attempt = _evaluate(paths, run, stop)
        status = run_status(out, run, budget)
        if attempt.ended == "failed":
            echo(f"{run.name}: evaluation failed ({attempt.error}); see {paths.log('eval')}")
        elif status.state == "done":
            echo(f"{run.name}: done {format_summary(status.summary)}")
    return status


def _train(
    paths: RunPaths, run: RunSpec, budget: Budget, status: RunStatus, stop: StopFlag, echo: Echo
) -> Attempt:
    """One training attempt: afresh when the run is pending, else `--resume`; recorded in its record."""
    fresh = status.state == "pending"
    if fresh:
        if paths.run_dir.exists():  # a start that never saved a checkpoint: begin again
            assert paths.run_dir.parent == paths.out
            shutil.rmtree(paths.run_dir)
        argv = ["train", "--config", run.config, "--seed", str(run.seed), "--run-dir", str(paths.run_dir)]
        for item in run.overrides:
            argv += ["--set", item]
        if budget.kind == "minutes":
            argv += ["--minutes", f"{budget.value:g}"]
    else:
        argv = ["train", "--run-dir", str(paths.run_dir), "--resume"]
    if budget.steps is not None:
        argv += ["--steps", str(budget.steps)]
    argv.append("--no-progress")
    where = "from the start" if fresh else f"resuming at step {status.steps}"
    spent = f", {status.minutes:.1f} min trained" if status.minutes is not None and not fresh else ""
    echo(f"{run.name}: training {where} ({budget.column()}{spent})")
    attempt = supervise("train" if fresh else "resume", argv, paths.log("train"), paths.pid, stop)
    record = RunRecord.load(paths.record)
    _add_attempt(record, attempt, argv)
    record.save(paths.record)
    return attempt


def _evaluate(paths: RunPaths, run: RunSpec, stop: StopFlag) -> Attempt:
    """`vlmrl eval` of the run's best (else last) checkpoint into eval/; recorded in its record."""
    argv = ["eval", str(paths.run_dir), "--out", str(paths.eval_dir), *run.eval.argv()]
    argv += ["--no-progress", "--json"]
    attempt = supervise("eval", argv, paths.log("eval"), paths.pid, stop)
    if attempt.ended == "finished" and not paths.eval_json.is_file():
        attempt.ended, attempt.error = "failed", "vlmrl eval exited 0 without writing eval.json"
    record = RunRecord.load(paths.record)
    _add_attempt(record, attempt, argv)
    record.save(paths.record)
    return attempt


def _add_attempt(record: RunRecord, attempt: Attempt, argv: list[str]) -> None:
    record.attempts.append(
        {
            "kind": attempt.kind,
            "argv": argv,
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(time.time() - attempt.wall_s)),
            "wall_s": round(attempt.wall_s, 2),
            "rc": attempt.rc,
            "ended": attempt.ended,
            "error": attempt.error,
        }
    )
    if attempt.ended == "failed":
        record.error = attempt.error
    elif attempt.ended in ("finished", "budget"):
        record.error = None
