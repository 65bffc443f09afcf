"""`vlmrl maps ...`: list shipped towns, describe a map, plan and draw routes, generate the towns."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vlmrl.core.errors import UserError
from vlmrl.core.files import FIGURE_SUFFIXES, check_output_file

MAP_HELP = "a shipped town name (see `vlmrl maps list`) or a path to any OpenDRIVE .xodr file"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl maps` and its sub-commands."""
    parser = subparsers.add_parser(
        "maps",
        help="road networks: list, info, route, render, generate",
        description="OpenDRIVE road networks compiled into lane graphs (cached), with spawn points and A* routes.",
    )
    actions = parser.add_subparsers(dest="maps_action", metavar="ACTION", required=True)

    listing = actions.add_parser("list", help="the towns shipped with vlmrl")
    listing.add_argument("--json", action="store_true", help="print a JSON list")
    listing.set_defaults(func=_list)

    info = actions.add_parser("info", help="lanes, junctions, spawn points, signals of a map")
    info.add_argument("map", metavar="MAP", help=MAP_HELP)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_info)

    route = actions.add_parser("route", help="plan an A* route between two spawn points (or positions)")
    route.add_argument("map", metavar="MAP", help=MAP_HELP)
    route.add_argument(
        "--from", dest="start", required=True, metavar="I", help="spawn index, or x,y[,yaw_deg]"
    )
    route.add_argument("--to", dest="goal", required=True, metavar="J", help="spawn index, or x,y[,yaw_deg]")
    route.add_argument("--json", action="store_true", help="print {length_m, waypoints, options} as JSON")
    route.set_defaults(func=_route)

    render = actions.add_parser("render", help="draw a map (and optionally a route) to a PNG")
    render.add_argument("map", metavar="MAP", help=MAP_HELP)
    render.add_argument(
        "-o",
        "--out",
        required=True,
        type=Path,
        metavar="FILE.png",
        help="image to write (.png, .pdf, .svg, .jpg)",
    )
    render.add_argument(
        "--route", nargs=2, metavar=("I", "J"), help="highlight the route between spawn points I, J"
    )
    render.add_argument("--force", action="store_true", help="overwrite an existing image")
    render.set_defaults(func=_render)

    generate = actions.add_parser("generate", help="write the project's own towns as OpenDRIVE files")
    generate.add_argument(
        "--out", type=Path, default=None, help="output folder (default: the package's towns)"
    )
    generate.add_argument("--names", nargs="+", metavar="NAME", help="towns to generate (default: all)")
    generate.add_argument(
        "--force", action="store_true", help="overwrite .xodr files in --out that differ from the towns"
    )
    generate.set_defaults(func=_generate)


def _list(args: argparse.Namespace) -> int:
    from vlmrl.maps.source import TOWNS_DIR, shipped_towns

    towns = shipped_towns()
    if args.json:
        print(json.dumps([{"name": name, "path": str(TOWNS_DIR / f"{name}.xodr")} for name in towns]))
        return 0
    if towns:
        print("Shipped towns:")
        for name in towns:
            print(f"  {name:<16} {TOWNS_DIR / f'{name}.xodr'}")
    else:
        print(f"No towns shipped in {TOWNS_DIR}; write them with `vlmrl maps generate`.")
    print("Any ASAM OpenDRIVE file loads by path too, e.g. `vlmrl maps info path/to/Town02.xodr`.")
    return 0


def map_summary(graph) -> dict:
    """The facts `vlmrl maps info` reports about a compiled map."""
    return {
        "name": graph.name,
        "lanes": graph.n_lanes,
        "junctions": graph.n_junctions,
        "junction_connectors": int((graph.lane_junction >= 0).sum()),
        "spawn_points": len(graph.spawn_points),
        "lane_length_m": round(float(graph.lane_length_m.sum()), 2),
        "signals": len(graph.signals),
        "conflict_pairs": len(graph.conflicts),
        "lane_change_links": int((graph.left_neighbor >= 0).sum() + (graph.right_neighbor >= 0).sum()),
        "points": len(graph.points),
        "bounds": [round(v, 2) for v in graph.bounds],
    }


def _info(args: argparse.Namespace) -> int:
    from vlmrl.maps import load_map

    summary = map_summary(load_map(args.map))
    if args.json:
        print(json.dumps(summary))
    else:
        width = max(len(k) for k in summary)
        for key, value in summary.items():
            print(f"{key:<{width}}  {value}")
    return 0


def _endpoint(text: str) -> int | tuple[float, ...]:
    """'12' -> spawn index 12; '10.5,-3' or '10.5,-3,90' -> a position (x, y[, yaw_deg])."""
    try:
        if "," in text:
            return tuple(float(part) for part in text.split(","))
        return int(text)
    except ValueError:
        raise UserError(f"route end {text!r} is neither a spawn index nor a position x,y[,yaw_deg]") from None


def _route_ends(start: str, goal: str) -> tuple[int | tuple[float, ...], int | tuple[float, ...]]:
    """Both ends parsed; UserError when they are the same place (a route of no length)."""
    ends = _endpoint(start), _endpoint(goal)
    if ends[0] == ends[1]:
        raise UserError(f"the route starts and ends at {start}: give two different points")
    return ends


def _route(args: argparse.Namespace) -> int:
    from vlmrl.maps import RoadOption, load_map, plan_route

    plan = plan_route(load_map(args.map), *_route_ends(args.start, args.goal))
    options = [RoadOption(code).name for code in plan.options.tolist()]
    if args.json:
        waypoints = [[round(x, 3), round(y, 3)] for x, y in plan.waypoints.tolist()]
        print(json.dumps({"length_m": round(plan.length_m, 3), "waypoints": waypoints, "options": options}))
        return 0
    print(f"route {args.start} -> {args.goal}: {plan.length_m:.1f} m, {len(plan.waypoints)} waypoints")
    start = 0
    for i in range(1, len(options) + 1):
        if i == len(options) or options[i] != options[start]:
            print(f"  waypoints {start:>4}-{i - 1:<4} {options[start]}")
            start = i
    return 0


def _render(args: argparse.Namespace) -> int:
    from vlmrl.maps import load_map, plan_route
    from vlmrl.maps.render import render_map

    out = check_output_file(args.out, "-o", args.force, FIGURE_SUFFIXES)
    ends = _route_ends(*args.route) if args.route else None
    graph = load_map(args.map)
    route = plan_route(graph, *ends) if ends else None
    title = None
    if route is not None:
        title = f"{graph.name}: route {args.route[0]} -> {args.route[1]}, {route.length_m:.0f} m"
    print(f"wrote {render_map(graph, out, route, title)}")
    return 0


def _generate(args: argparse.Namespace) -> int:
    """The package's own towns folder is regenerated in place; in any other folder a different file of
    a town's name is the user's, replaced only with --force."""
    from vlmrl.maps.generate import generate_towns
    from vlmrl.maps.source import TOWNS_DIR

    for path in generate_towns(args.out or TOWNS_DIR, args.names, force=args.force or args.out is None):
        print(f"wrote {path}")
    return 0
