"""`vlmrl bench <name>`: dispatches to the benchmark modules of this package."""

from __future__ import annotations

import argparse
import importlib
import json

# Each module exposes `add_arguments(parser)` and `run(args) -> dict` (the JSON result).
BENCHMARKS = {
    "maps": "vlmrl.bench.maps",
    "sim": "vlmrl.bench.sim",
    "encoder": "vlmrl.bench.encoder",
    "train": "vlmrl.bench.train",
    "learn": "vlmrl.bench.learn",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl bench` with one sub-command per benchmark."""
    parser = subparsers.add_parser("bench", help="throughput benchmarks, printing JSON")
    bench_sub = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    for name, module_name in BENCHMARKS.items():
        module = importlib.import_module(module_name)
        sub = bench_sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.add_arguments(sub)
        sub.add_argument("--json", action="store_true", help="print only the JSON object")
        sub.set_defaults(func=lambda args, m=module: _run(m, args))


def _run(module, args: argparse.Namespace) -> int:
    result = module.run(args)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0
