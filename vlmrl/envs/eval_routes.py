"""The fixed routes of a map: 10 test and 10 validation spawn-point pairs, derived deterministically.

The reference's eval pairs are CARLA spawn indices of Town02, which do not exist on a bare OpenDRIVE
map, so every map gets its routes the same way: candidate pairs drawn by a fixed-seed generator,
kept when the route crosses at least `MIN_JUNCTIONS` junctions and is 150-800 m long, with distinct
start points. The same spawn points give the same routes on every machine.

Test routes (`eval_routes`, what the paper reports) use `SELECTION_SEED`. Validation routes (for
choosing checkpoints, never the test routes) follow the same rule from `VALIDATION_SEED` and never
start where a test route starts, so no (start, goal) pair and no start point is shared.
"""

from __future__ import annotations

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.maps import LaneGraph, plan_route
from vlmrl.render.static import graph_key

N_EVAL_ROUTES = 10
MIN_JUNCTIONS = 3
MIN_LENGTH_M = 150.0
MAX_LENGTH_M = 800.0
SELECTION_SEED = 20240601
VALIDATION_SEED = SELECTION_SEED + 1
MAX_CANDIDATES = 3000
SPLITS = ("test", "validation")

_CACHE: dict[tuple, list[tuple[int, int]]] = {}


def junctions_crossed(graph: LaneGraph, lanes: np.ndarray) -> int:
    """Number of distinct junctions a route's lanes pass through."""
    ids = graph.lane_junction[np.unique(lanes)]
    return len(np.unique(ids[ids >= 0]))


def eval_routes(graph: LaneGraph) -> list[tuple[int, int]]:
    """The map's 10 test routes as (start, goal) spawn indices (fewer junctions accepted on tiny maps)."""
    key = ("test", *graph_key(graph))
    if key not in _CACHE:
        _CACHE[key] = _derive(graph, SELECTION_SEED, frozenset(), "evaluation")
    return _CACHE[key]


def validation_routes(graph: LaneGraph) -> list[tuple[int, int]]:
    """The map's 10 validation routes: the test routes' rule, another seed, none of their start points."""
    key = ("validation", *graph_key(graph))
    if key not in _CACHE:
        test_starts = frozenset(start for start, _ in eval_routes(graph))
        _CACHE[key] = _derive(graph, VALIDATION_SEED, test_starts, "validation")
    return _CACHE[key]


def routes_for(graph: LaneGraph, split: str) -> list[tuple[int, int]]:
    """The routes of one split: `test` or `validation`."""
    if split not in SPLITS:
        raise UserError(f"unknown route split {split!r}: use one of {', '.join(SPLITS)}")
    return eval_routes(graph) if split == "test" else validation_routes(graph)


def _derive(graph: LaneGraph, seed: int, excluded_starts: frozenset[int], what: str) -> list[tuple[int, int]]:
    n = len(graph.spawn_points)
    if n < 2:
        raise UserError(f"map {graph.name!r} has {n} spawn point(s): {what} routes need at least two")
    rng = np.random.default_rng(seed)
    candidates: list[tuple[int, int, int, float]] = []
    for _ in range(MAX_CANDIDATES):
        start, goal = (int(i) for i in rng.choice(n, 2, replace=False))
        if start in excluded_starts:
            continue
        try:
            plan = plan_route(graph, start, goal)
        except UserError:
            continue
        candidates.append((start, goal, junctions_crossed(graph, plan.lanes), plan.length_m))
        strict = _select(candidates, MIN_JUNCTIONS, MIN_LENGTH_M)
        if len(strict) == N_EVAL_ROUTES:
            return strict
    best: list[tuple[int, int]] = []
    for min_junctions in range(MIN_JUNCTIONS - 1, -1, -1):
        relaxed = _select(candidates, min_junctions, 20.0)
        if len(relaxed) == N_EVAL_ROUTES:
            return relaxed
        best = max(best, relaxed, key=len)
    if excluded_starts:
        raise UserError(
            f"map {graph.name!r}: found only {len(best)} of {N_EVAL_ROUTES} {what} routes that start away "
            f"from its {len(excluded_starts)} test routes ({n} spawn points): use a larger map"
        )
    raise UserError(f"map {graph.name!r}: could not find {N_EVAL_ROUTES} reachable {what} routes")


def _select(
    candidates: list[tuple[int, int, int, float]], min_junctions: int, min_length_m: float
) -> list[tuple[int, int]]:
    """The first candidates (in drawing order) that meet the criteria, one per start point."""
    chosen: list[tuple[int, int]] = []
    starts: set[int] = set()
    for start, goal, junctions, length in candidates:
        if junctions >= min_junctions and min_length_m <= length <= MAX_LENGTH_M and start not in starts:
            chosen.append((start, goal))
            starts.add(start)
            if len(chosen) == N_EVAL_ROUTES:
                break
    return chosen
