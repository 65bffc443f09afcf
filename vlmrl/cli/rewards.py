"""`vlmrl rewards list [--json]`: the registered reward methods, what each is, whether it needs a VLM."""

from __future__ import annotations

import argparse
import json


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("rewards", help="the reward methods a config can select")
    rewards_sub = parser.add_subparsers(dest="rewards_command", metavar="COMMAND", required=True)
    add_list_command(rewards_sub)


def add_list_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "list", help="list registered reward methods (name, description, needs_vlm)"
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list with defaults and prompts")
    parser.set_defaults(func=run_list)


def run_list(args: argparse.Namespace) -> int:
    from vlmrl.rewards import REGISTRY

    rows = []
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
    print(f"{'name':<{width}}  vlm  description")
    for row in rows:
        print(f"{row['name']:<{width}}  {'yes' if row['needs_vlm'] else 'no ':<3}  {row['description']}")
    return 0
