"""The `vlmrl` command: one entry point whose sub-commands are registered by the rooms that own them."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from typing import NoReturn

from vlmrl.cli.stopping import signals_interrupt
from vlmrl.config import MAX_SEED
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


class Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (what was wrong, where to read more) instead of the usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every room's sub-commands (their parsers are `Parser`s too)."""
    parser = Parser(
        prog="vlmrl",
        description="Safe-driving RL with vision-language-model rewards (VLM-RL) on an embedded simulator or CARLA.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; a UserError prints one line and exits 2, Ctrl-C exits 130 and SIGTERM 143 (both
    after the command's own clean-up: a half-written video or output is removed, as on Ctrl-C)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    received: list[int] = []
    try:
        with signals_interrupt((signal.SIGTERM,), received):  # train and experiment set their own
            check_common(args)
            return int(args.func(args) or 0)
    except UserError as exc:
        print(f"vlmrl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("vlmrl: interrupted", file=sys.stderr)
        return 128 + received[0] if received else 130


def check_common(args: argparse.Namespace) -> None:
    """The flags that mean the same in every command, checked here once before any command runs: a
    `--seed` lies in 0..MAX_SEED (numpy rejects a negative one only deep inside the run)."""
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise UserError(f"--seed {seed}: a seed is a whole number from 0 to {MAX_SEED}")


if __name__ == "__main__":
    sys.exit(main())
