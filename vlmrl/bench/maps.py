"""Map speed: compile, load from cache, 10k nearest-lane lookups, one A* route (targets 2 s, 0.2 s, 20 ms, 5 ms)."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SHARED_TOWN02 = Path(__file__).resolve().parents[2].parent / "shared" / "maps" / "carla" / "Town02.xodr"
TARGETS = {"compile_s": 2.0, "load_from_cache_s": 0.2, "nearest_10k_ms": 20.0, "route_median_ms": 5.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `vlmrl bench maps` (map, route pairs, repeats, seed)."""
    parser.add_argument(
        "--map", default=None, help="map to measure (default: shared Town02, else a shipped town)"
    )
    parser.add_argument(
        "--pairs", type=int, default=50, help="random spawn-point pairs to route (default 50)"
    )
    parser.add_argument(
        "--repeats", type=int, default=5, help="timed repeats of each step, median kept (default 5)"
    )
    parser.add_argument("--seed", type=int, default=0)


def _default_map() -> str:
    from vlmrl.core.errors import UserError
    from vlmrl.maps.source import shipped_towns

    if SHARED_TOWN02.is_file():
        return str(SHARED_TOWN02)
    towns = shipped_towns()
    if not towns:
        raise UserError(
            "no map to benchmark: pass --map FILE.xodr or generate towns with `vlmrl maps generate`"
        )
    return towns[0]


def _median_s(step, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def run(args: argparse.Namespace) -> dict:
    """Time compile, cached load, nearest lookups and routing (median of --repeats) against TARGETS."""
    from vlmrl.core.errors import UserError
    from vlmrl.maps import load_map, plan_route
    from vlmrl.maps.compile import compile_lane_graph
    from vlmrl.maps.source import resolve_map

    for flag, value in (("--pairs", args.pairs), ("--repeats", args.repeats)):
        if value < 1:
            raise UserError(f"{flag} must be at least 1, got {value}")
    map_arg = args.map or _default_map()
    source = resolve_map(map_arg)
    compile_s = _median_s(lambda: compile_lane_graph(source), args.repeats)
    with tempfile.TemporaryDirectory() as cache:
        load_map(map_arg, cache_dir=Path(cache))
        # A usable graph: the cached arrays plus the k-d tree that the first lookup builds.
        cache_s = _median_s(
            lambda: load_map(map_arg, cache_dir=Path(cache)).nearest(np.zeros((1, 2))), args.repeats
        )
        graph = load_map(map_arg, cache_dir=Path(cache))

    if len(graph.spawn_points) < 2:
        raise UserError(f"map {graph.name!r} has {len(graph.spawn_points)} spawn points: routing needs two")
    rng = np.random.default_rng(args.seed)
    # Vehicle-like queries: near lane centres (sigma 1.5 m), heading along the lane give or take 15 degrees.
    picked = rng.integers(0, len(graph.points), 10_000)
    xy = graph.points[picked] + rng.normal(0.0, 1.5, (10_000, 2))
    yaw = graph.point_yaw[picked] + rng.normal(0.0, np.radians(15.0), 10_000)
    graph.nearest(xy)
    nearest_s = _median_s(lambda: graph.nearest(xy), args.repeats)
    nearest_yaw_s = _median_s(lambda: graph.nearest(xy, yaw), args.repeats)

    route_times, failed = [], 0
    for _ in range(args.pairs):
        i, j = rng.choice(len(graph.spawn_points), 2, replace=False)
        start = time.perf_counter()
        try:
            plan_route(graph, int(i), int(j))
        except UserError:
            failed += 1
            continue
        route_times.append(time.perf_counter() - start)
    result: dict[str, Any] = {
        "map": graph.name,
        "lanes": graph.n_lanes,
        "points": len(graph.points),
        "spawn_points": len(graph.spawn_points),
        "compile_s": round(compile_s, 4),
        "load_from_cache_s": round(cache_s, 4),
        "nearest_10k_ms": round(nearest_s * 1e3, 2),
        "nearest_10k_with_yaw_ms": round(nearest_yaw_s * 1e3, 2),
        "route_median_ms": round(float(np.median(route_times)) * 1e3, 3) if route_times else None,
        "route_max_ms": round(max(route_times) * 1e3, 3) if route_times else None,
        "routes": len(route_times),
        "unreachable_pairs": failed,
    }
    result["targets"] = TARGETS
    result["meets_targets"] = all(result[k] is not None and result[k] < v for k, v in TARGETS.items())
    return result
