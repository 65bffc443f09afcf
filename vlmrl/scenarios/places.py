"""Where a scenario can happen on a lane graph: spawn points upstream / downstream of a lane, the route
through a spot, where on that route a lane begins, and the connectors whose paths cross (the searches the
presets' spot finders share)."""

from __future__ import annotations

from collections import deque

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.core.graph import LaneGraph
from vlmrl.maps import RoutePlan, plan_route


def spawns_before(graph: LaneGraph, lane: int, min_m: float, max_m: float) -> list[tuple[float, int]]:
    """(distance m, spawn index) of the spawn points from which driving min_m..max_m along predecessor
    lanes reaches the start of `lane`, nearest first (ties by index)."""
    found: dict[int, float] = {}
    # Each queue entry: a lane and the distance from its end to the start of `lane`.
    queue = deque((p, 0.0) for p in graph.predecessors[lane])
    seen: set[int] = set()
    while queue:
        here, to_target = queue.popleft()
        if here in seen or to_target > max_m:
            continue
        seen.add(here)
        length = float(graph.lane_length_m[here])
        for index in np.flatnonzero(graph.spawn_lane == here):
            distance = to_target + length - float(graph.spawn_s[index])
            if min_m <= distance <= max_m:
                found[int(index)] = min(distance, found.get(int(index), np.inf))
        queue.extend((p, to_target + length) for p in graph.predecessors[here])
    return sorted((d, i) for i, d in found.items())


def spawns_after(graph: LaneGraph, lane: int, min_m: float, max_m: float) -> list[tuple[float, int]]:
    """(distance m, spawn index) of the spawn points min_m..max_m along successor lanes beyond the end of
    `lane`, nearest first."""
    found: dict[int, float] = {}
    queue = deque((q, 0.0) for q in graph.successors[lane])  # a lane and the distance to its start
    seen: set[int] = set()
    while queue:
        here, to_start = queue.popleft()
        if here in seen or to_start > max_m:
            continue
        seen.add(here)
        for index in np.flatnonzero(graph.spawn_lane == here):
            distance = to_start + float(graph.spawn_s[index])
            if min_m <= distance <= max_m:
                found[int(index)] = min(distance, found.get(int(index), np.inf))
        queue.extend((q, to_start + float(graph.lane_length_m[here])) for q in graph.successors[here])
    return sorted((d, i) for i, d in found.items())


def route_through(
    graph: LaneGraph, lanes: tuple[int, ...], before_m: tuple[float, float], after_m: tuple[float, float]
) -> tuple[int, int, RoutePlan] | None:
    """(start, goal, plan) of the ego route that drives `lanes` in order, starting before_m (min, max)
    metres before the first and ending after_m beyond the last; the nearest such spawn points whose
    shortest route really takes these lanes, or None."""
    for _, start in spawns_before(graph, lanes[0], *before_m):
        for _, goal in spawns_after(graph, lanes[-1], *after_m):
            try:
                plan = plan_route(graph, start, goal)
            except UserError:
                continue
            if takes_lanes(plan, lanes):
                return start, goal, plan
    return None


def driven_lanes(plan: RoutePlan) -> list[int]:
    """The lanes the route drives, in order, each once (its waypoints' lanes without repeats)."""
    return [int(lane) for i, lane in enumerate(plan.lanes) if i == 0 or lane != plan.lanes[i - 1]]


def takes_lanes(plan: RoutePlan, lanes: tuple[int, ...]) -> bool:
    """Whether the route drives `lanes` one after the other (each lane's waypoints follow the previous')."""
    driven = driven_lanes(plan)
    n = len(lanes)
    return any(tuple(driven[i : i + n]) == lanes for i in range(len(driven) - n + 1))


def route_distance_to(plan: RoutePlan, lane: int) -> float:
    """Distance m along the route's waypoints to its first waypoint on `lane` (ValueError if none)."""
    on_lane = np.flatnonzero(plan.lanes == lane)
    if not on_lane.size:
        raise ValueError(f"the route does not drive lane {lane}")
    steps = np.linalg.norm(np.diff(plan.waypoints[: on_lane[0] + 1], axis=0), axis=1)
    return float(steps.sum())


def crossing_connectors(graph: LaneGraph) -> dict[int, list[int]]:
    """Per connector, the connectors of its junction whose paths cross it (graph.conflicts, both ways),
    leaving out merges and splits: those that leave from or lead into one of its own lanes."""
    crossing: dict[int, list[int]] = {}
    for a, b in graph.conflicts.tolist():
        same_start = not set(graph.predecessors[a]).isdisjoint(graph.predecessors[b])
        same_end = not set(graph.successors[a]).isdisjoint(graph.successors[b])
        if not (same_start or same_end):
            crossing.setdefault(a, []).append(b)
            crossing.setdefault(b, []).append(a)
    return crossing
