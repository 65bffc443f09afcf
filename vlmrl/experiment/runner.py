"""Running a plan: every run that is not done is trained and tested (`execute`), by local worker threads
or Ray tasks (`executors`), under a lock on the suite folder, with suite.json kept up to date.

Suite folder:
  suite.json               the grid, the budget and each run's status (rewritten by the driver)
  <run>/                   a `vlmrl train` run folder; <run>/eval/eval.json once it is tested
  logs/<run>.json          the run's attempts (command, wall time, exit code, how it ended); one writer
  logs/<run>.train.log     the output of its `vlmrl train` attempts, appended
  logs/<run>.eval.log      the output of its `vlmrl eval`
  logs/<run>.pid           the child process working on the run, while it runs
  logs/suite.lock          held by the one driver working in the folder
What a run needs is read from its folder (`runfiles`), never from suite.json.
"""

from __future__ import annotations

import fcntl
import os
import socket
import time
from pathlib import Path
from typing import IO

from vlmrl.core.errors import UserError
from vlmrl.experiment.execute import Echo, echo_stderr
from vlmrl.experiment.executors import CPUS_PER_RUN, run_local, run_ray
from vlmrl.experiment.plan import LOGS_DIR, MANIFEST_FORMAT, Plan
from vlmrl.experiment.runfiles import RunStatus, run_status, write_json
from vlmrl.experiment.supervise import HEARTBEAT_S, restore_sigint
from vlmrl.experiment.tables import print_plan, print_results

# CPUS_PER_RUN and print_plan are here for `vlmrl experiment --dry-run` (vlmrl.cli.experiment).
__all__ = ["CPUS_PER_RUN", "check_not_busy", "print_plan", "run_suite", "statuses", "write_manifest"]

LOCK_FILE = "suite.lock"


def statuses(plan: Plan) -> dict[str, RunStatus]:
    """Every run's status, read from its files, in grid order."""
    return {run.name: run_status(plan.out, run, plan.budget) for run in plan.runs}


def write_manifest(plan: Plan, current: dict[str, RunStatus], state: str) -> None:
    """suite.json: the plan's identity (what a restart must repeat), its flags and each run's status."""
    counts: dict[str, int] = {}
    for status in current.values():
        counts[status.state] = counts.get(status.state, 0) + 1
    document = {
        "format": MANIFEST_FORMAT,
        **plan.identity(),
        "flags": plan.flags(),
        "reproduces": plan.suite_def.reproduces,
        "not_run": list(plan.not_run),
        "state": state,
        "counts": counts,
        "status": {name: status.to_json() for name, status in current.items()},
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(plan.manifest_path, document)


class _SuiteLock:
    """An exclusive lock on the suite folder while a suite runs in it (one driver per folder)."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOGS_DIR / LOCK_FILE
        self.handle: IO[str] | None = None

    def __enter__(self) -> _SuiteLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.handle = open(self.path, "a+")  # noqa: SIM115  (closed in __exit__)
        try:
            fcntl.flock(self.handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.handle.seek(0)
            holder = self.handle.read().strip() or "another process"
            self.handle.close()
            raise UserError(
                f"another `vlmrl experiment` ({holder}) is running in {self.path.parent.parent}: "
                "wait for it to end or stop it with Ctrl-C"
            ) from None
        self.handle.seek(0)
        self.handle.truncate()
        self.handle.write(f"pid {os.getpid()} on {socket.gethostname()}")
        self.handle.flush()
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.handle is not None
        self.handle.close()


def check_not_busy(current: dict[str, RunStatus]) -> None:
    """UserError if a process left by a killed suite is still training or evaluating one of the runs."""
    for name, status in current.items():
        if status.busy_pid is not None:
            raise UserError(
                f"run {name} is still being worked on by pid {status.busy_pid} (left by an earlier suite that "
                f"was killed): wait for it to end or stop it with `kill -INT {status.busy_pid}`, then rerun"
            )


def run_suite(plan: Plan, *, jobs: int = 1, ray_address: str | None = None, echo: Echo = echo_stderr) -> int:
    """Run what the plan still needs; 0 when every run is done, 1 if some failed, 130 when interrupted."""
    try:
        plan.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create --out {plan.out}: {exc.strerror}") from None
    restore_sigint()
    with _SuiteLock(plan.out):
        current = statuses(plan)
        check_not_busy(current)
        write_manifest(plan, current, "running")
        todo = [run for run in plan.runs if current[run.name].state != "done"]
        counts = {state: sum(s.state == state for s in current.values()) for state in ("done", "trained")}
        workers = f"Ray at {ray_address}" if ray_address else f"{jobs} at a time"
        echo(
            f"vlmrl experiment: {plan.suite}, {len(plan.runs)} runs ({counts['done']} done, "
            f"{counts['trained']} to evaluate, {len(todo) - counts['trained']} to train), "
            f"{plan.budget.column()} each, {workers} -> {plan.out}"
        )
        interrupted = False
        last_beat = time.monotonic()

        def heartbeat(force: bool = False) -> None:
            nonlocal last_beat, current
            if force or time.monotonic() - last_beat >= HEARTBEAT_S:
                last_beat = time.monotonic()
                current = statuses(plan)
                write_manifest(plan, current, "running")

        try:
            if ray_address:
                interrupted = run_ray(plan, todo, ray_address, echo, heartbeat)
            else:
                interrupted = run_local(plan, todo, jobs, echo, heartbeat)
        finally:
            current = statuses(plan)
            finished = all(s.state == "done" for s in current.values())
            state = "done" if finished else ("interrupted" if interrupted else "incomplete")
            write_manifest(plan, current, state)
    print_results(current)
    if interrupted:
        echo(
            f"vlmrl experiment: interrupted; rerun `vlmrl experiment {plan.flags()} --out {plan.out}` to continue"
        )
        return 130
    if not finished:
        failed = [name for name, s in current.items() if s.state != "done"]
        echo(
            f"vlmrl experiment: {len(failed)} run(s) not done ({', '.join(failed)}); logs in {plan.out / LOGS_DIR}"
        )
        return 1
    echo(f"vlmrl experiment: all {len(current)} runs done; wrote {plan.manifest_path}")
    return 0
