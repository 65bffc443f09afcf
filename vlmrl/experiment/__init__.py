"""Experiment suites: the paper's studies (Tables 1-5, Figs. 16-17) as grids of training runs, each
followed by `vlmrl eval` of its best (else last) checkpoint; resumable, local worker processes or Ray.

`suites` holds the studies as data, `plan` expands and checks one, `runner` runs it (docs/experiments.md):
`executors` runs each run in a worker thread or a Ray task, `execute` trains and tests one run through
`vlmrl train` / `vlmrl eval` subprocesses that `supervise` watches, and `runfiles` reads a run's state from
its folder; `tables` prints the grid and the results.
"""

from vlmrl.experiment.execute import execute_run
from vlmrl.experiment.executors import default_jobs
from vlmrl.experiment.plan import Budget, Plan, RunSpec, build_plan, make_budget
from vlmrl.experiment.runfiles import run_status
from vlmrl.experiment.runner import run_suite
from vlmrl.experiment.suites import SUITES, public_suites

__all__ = [
    "SUITES",
    "Budget",
    "Plan",
    "RunSpec",
    "build_plan",
    "default_jobs",
    "execute_run",
    "make_budget",
    "public_suites",
    "run_status",
    "run_suite",
]
