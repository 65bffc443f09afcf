"""`vlmrl rewards list [--json]`: the registered reward methods, what each is, whether it needs a VLM.

Descriptions name parameters, not values (configs override them); the table prints each method's defaults.
"""

from __future__ import annotations

import argparse
import json
import textwrap
from typing import Any

TABLE_WIDTH = 110


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl rewards`."""
    parser = subparsers.add_parser("rewards", help="the reward methods a config can select")
    rewards_sub = parser.add_subparsers(dest="rewards_command", metavar="COMMAND", required=True)
    add_list_command(rewards_sub)


def add_list_command(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl rewards list`."""
    parser = subparsers.add_parser(
        "list", help="list registered reward methods (name, needs_vlm, description, default params)"
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list with defaults and prompts")
    parser.set_defaults(func=run_list)


def run_list(args: argparse.Namespace) -> int:
    """Print every registered reward method (or --json)."""
    from vlmrl.rewards import REGISTRY

    rows: list[dict[str, Any]] = []
    for name, cls in REGISTRY.items():
        method = cls()
        rows.append(
            {
                "name": name,
                "paper_name": cls.paper_name,
                "description": cls.description,
                "needs_vlm": cls.needs_vlm,
                "prompts": method.prompts(),
                "params": method.params.model_dump(),
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    width = max(len(row["name"]) for row in rows)
    indent = " " * (width + 7)
    print(f"{'name':<{width}}  vlm  description")
    for row in rows:
        head = f"{row['name']:<{width}}  {'yes' if row['needs_vlm'] else 'no ':<3}  "
        print(_wrap(row["description"], head, indent))
        defaults = format_defaults(row["params"])
        if defaults:
            print(_wrap(defaults, indent, indent + "  "))
    return 0


def format_defaults(params: dict[str, Any]) -> str:
    """`defaults: name=value, ...` for the numeric params (prompts are long: `--json` shows them)."""
    numbers = [
        f"{key}={value:g}"
        for key, value in params.items()
        if isinstance(value, int | float) and not isinstance(value, bool)
    ]
    return "defaults: " + ", ".join(numbers) if numbers else ""


def _wrap(text: str, first: str, rest: str) -> str:
    return textwrap.fill(
        text, TABLE_WIDTH, initial_indent=first, subsequent_indent=rest, break_on_hyphens=False
    )
