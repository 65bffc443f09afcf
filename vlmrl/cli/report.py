"""`vlmrl report`: tables, IQM with bootstrap CIs, learning curves and reward traces for trained runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl report`."""
    parser = subparsers.add_parser(
        "report",
        help="tables, IQM/CIs, learning curves and reward traces for run folders or a suite of them",
        description="Group runs by method (seeds are the repeats) and write, into -o DIR: the paper's "
        "training and test tables as Markdown and CSV (mean ± std, the best in bold), the IQM of SR and "
        "RC with 95% stratified bootstrap CIs (rliable), learning curves against env steps and "
        "wall-clock minutes, reward traces of evaluation episodes, and index.md linking them all.",
    )
    parser.add_argument(
        "inputs", nargs="+", metavar="RUN_OR_SUITE", help="run folders, or folders whose subfolders are runs"
    )
    parser.add_argument("-o", "--out", type=Path, required=True, metavar="DIR", help="the report's folder")
    parser.add_argument("--force", action="store_true", help="write into a folder that already has files")
    parser.add_argument(
        "--traces",
        type=int,
        default=1,
        metavar="N",
        help="reward traces per method: its first run with a checkpoint, on the first N test routes its "
        "eval.json drove (else routes 0..N-1); default 1, 0 for none",
    )
    parser.add_argument(
        "--trace-routes", type=int, nargs="+", metavar="I", help="trace these test route indices instead of N"
    )
    parser.add_argument(
        "--trace-max-steps",
        type=int,
        metavar="N",
        help="end a traced episode after N steps (default: the eval's --max-steps, else 1500)",
    )
    parser.add_argument(
        "--bootstrap-reps",
        type=int,
        default=5000,
        metavar="N",
        help="bootstrap resamples for the CIs (default 5000)",
    )
    parser.add_argument("--quiet", action="store_true", help="print only the index.md path")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Check every input, then write the report and print where."""
    from vlmrl.report import prepare, write

    plan = prepare(
        args.inputs,
        args.out,
        force=args.force,
        traces_per_method=args.traces,
        trace_routes=args.trace_routes,
        trace_max_steps=args.trace_max_steps,
        reps=args.bootstrap_reps,
        progress=not args.quiet,
    )
    written = write(plan)
    if not args.quiet:
        for note in plan.notes:
            print(f"vlmrl report: note: {note}", file=sys.stderr)
    print(f"wrote {written['index']}")
    return 0
