"""The `vlmrl` command: one entry point whose sub-commands are registered by the rooms that own them."""

from __future__ import annotations

import argparse
import importlib
import sys

from vlmrl.core.errors import UserError

# Each module exposes `register(subparsers)`, adding its sub-command(s) with `set_defaults(func=...)`.
# Imports inside those modules stay light so that `vlmrl --help` is fast; heavy imports live in `func`.
COMMAND_MODULES = (
    "vlmrl.doctor",
    "vlmrl.cli.maps",
    "vlmrl.cli.rewards",
    "vlmrl.cli.vlm",
    "vlmrl.cli.drive",
    "vlmrl.cli.train",
    "vlmrl.cli.eval",
    "vlmrl.cli.report",
    "vlmrl.cli.bench",
    "vlmrl.cli.experiment",
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every room's sub-commands."""
    parser = argparse.ArgumentParser(
        prog="vlmrl",
        description="Safe-driving RL with vision-language-model rewards (VLM-RL) on an embedded simulator or CARLA.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; a UserError prints one line and exits 2, Ctrl-C exits 130."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"vlmrl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("vlmrl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
