"""`vlmrl experiment`: run one of the paper's studies as a resumable grid of training runs plus tests."""

from __future__ import annotations

import argparse
import importlib.util
import signal
import sys
from pathlib import Path

from vlmrl.cli.stopping import signals_interrupt


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl experiment`."""
    parser = subparsers.add_parser(
        "experiment",
        help="run a study of the paper (main, ablation, clip-size, towns, traffic, ppo) as a resumable suite",
        description="Train every (config, seed) of a suite, then `vlmrl eval` each run's best (else last) "
        "checkpoint on the test routes. The suite folder holds suite.json and one run folder per run; "
        "rerunning the same command redoes only what is missing or was interrupted (docs/experiments.md).",
    )
    parser.add_argument(
        "suite", nargs="?", metavar="SUITE", help="main, ablation, clip-size, towns, traffic or ppo"
    )
    parser.add_argument("--list", action="store_true", help="list the suites and exit")
    parser.add_argument(
        "--steps", type=int, metavar="N", help="env steps per run (default 1000000, the paper's)"
    )
    parser.add_argument(
        "--budget-minutes",
        type=float,
        metavar="M",
        help="equal wall-clock minutes of training per run instead",
    )
    parser.add_argument("--seeds", type=int, default=3, metavar="K", help="seeds per row (default 3)")
    parser.add_argument(
        "--jobs", type=int, metavar="J", help="runs at a time (default: CPUs / 2; 1 on a 2-core machine)"
    )
    parser.add_argument("--out", type=Path, metavar="DIR", help="suite folder (default experiments/SUITE)")
    parser.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key in every run",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="print the grid and each run's status; write nothing"
    )
    parser.add_argument(
        "--ray",
        metavar="auto|ADDRESS",
        help="run each run as a Ray task (2 CPUs): auto = the running cluster, else a local one; or its address",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check everything, then print the grid (--dry-run) or run it."""
    from vlmrl.core.errors import UserError

    if args.list:
        print_suite_list()
        return 0
    from vlmrl.experiment import build_plan, default_jobs, make_budget, public_suites, run_suite
    from vlmrl.experiment.runner import CPUS_PER_RUN, print_plan, statuses

    if args.suite is None:
        raise UserError(f"name a suite: one of {', '.join(public_suites())} (or --list)")
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs must be at least 1, got {args.jobs}")
    if args.ray is not None:
        if args.jobs is not None:
            raise UserError(
                "--jobs sizes the local workers; with --ray every run asks Ray for 2 CPUs: drop --jobs"
            )
        if importlib.util.find_spec("ray") is None:
            raise UserError("--ray needs Ray, which is not installed: pip install 'vlmrl[ray]'")
    budget = make_budget(args.steps, args.budget_minutes)
    plan = build_plan(args.suite, budget, args.seeds, args.sets, args.out, download_weights=not args.dry_run)
    jobs = args.jobs or default_jobs()
    if args.dry_run:
        if args.ray:
            workers = f"as Ray tasks of {CPUS_PER_RUN} CPUs ({args.ray})"
        elif args.jobs is None:
            workers = f"{jobs} at a time ({CPUS_PER_RUN} CPUs per run: one learner, one labeller thread)"
        else:
            workers = f"{jobs} at a time (--jobs)"
        print_plan(plan, statuses(plan), workers)
        return 0
    received: list[int] = []  # the stop signals, in order; the first sets the exit code (130 or 143)
    try:  # SIGINT and SIGTERM stop the suite alike: every run checkpoints first
        with signals_interrupt((signal.SIGINT, signal.SIGTERM), received):
            rc = run_suite(plan, jobs=jobs, ray_address=args.ray)
    except KeyboardInterrupt:  # stopped before any run began or after they all ended
        print("vlmrl experiment: interrupted", file=sys.stderr)
        rc = 130
    return 128 + received[0] if rc == 130 and received else rc


def print_suite_list() -> None:
    """Every suite with its rows and what it reproduces."""
    from vlmrl.experiment.suites import SUITES, public_suites

    width = max(len(name) for name in public_suites())
    for name in public_suites():
        suite = SUITES[name]
        rows = ", ".join(e.paper + (" (not run)" if e.missing else "") for e in suite.entries)
        print(f"{name:<{width}}  {suite.reproduces}: {rows}", file=sys.stdout)
