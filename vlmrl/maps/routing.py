"""A* routing on the lane graph: metric costs, lane changes where allowed, dense 1 m waypoints out."""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.core.graph import LaneGraph
from vlmrl.maps.codes import RoadOption

LANE_CHANGE_COST_M = (
    10.0  # penalty of one lane change, in metres of driving (>= any lane spacing: keeps A* exact)
)
MIN_LANE_CHANGE_M = 10.0  # a lane change needs at least this much lane ahead of it
LANE_CHANGE_LENGTH_M = 10.0  # distance over which the waypoints move across to the new lane
WAYPOINT_SPACING_M = 1.0
MAX_SNAP_M = 10.0  # a position farther than this (about three lane widths) from every lane is off the map

Endpoint = int | tuple[float, float] | tuple[float, float, float]


@dataclass(frozen=True)
class RoutePlan:
    """A planned route: waypoints at ~1 m along the lanes, the road option and lane of each, its length."""

    waypoints: np.ndarray  # float64 (K,2)
    yaw_rad: np.ndarray  # float64 (K,)
    options: np.ndarray  # int8 (K,) RoadOption codes
    lanes: np.ndarray  # int64 (K,) lane of each waypoint
    length_m: float  # length of the waypoint polyline
    cost_m: float  # what A* minimised: distance along lanes plus LANE_CHANGE_COST_M per lane change


@dataclass(frozen=True)
class _Place:
    lane: int
    s: float


@dataclass(frozen=True)
class _Leg:
    """Driving `lane` from fraction f0 to f1 of its length; with `target` != lane, changing into `target`."""

    lane: int
    target: int
    f0: float
    f1: float


def plan_route(graph: LaneGraph, start: Endpoint, goal: Endpoint) -> RoutePlan:
    """Shortest route from start to goal (spawn indices or poses x, y[, yaw_deg]); UserError if unreachable."""
    origin, target = _locate(graph, start, "start"), _locate(graph, goal, "goal")
    legs, cost = _search(graph, origin, target)
    if legs is None:
        raise UserError(
            f"no route from {_describe(start)} to {_describe(goal)} on map {graph.name!r}: "
            "the goal cannot be reached along the lanes' driving direction; pick other points"
        )
    return _assemble(graph, legs, cost)


def _describe(endpoint: Endpoint) -> str:
    return (
        f"spawn point {endpoint}" if isinstance(endpoint, int | np.integer) else f"position {tuple(endpoint)}"
    )


def _locate(graph: LaneGraph, endpoint: Endpoint, role: str) -> _Place:
    if isinstance(endpoint, int | np.integer) and not isinstance(endpoint, bool):
        count = len(graph.spawn_points)
        if not 0 <= endpoint < count:
            raise UserError(
                f"{role} spawn point {endpoint} is out of range: map {graph.name!r} has spawn points 0..{count - 1}"
            )
        return _Place(int(graph.spawn_lane[endpoint]), float(graph.spawn_s[endpoint]))
    pose = np.asarray(endpoint, dtype=np.float64).reshape(-1)
    if pose.shape not in ((2,), (3,)) or not np.all(np.isfinite(pose)):
        raise UserError(f"{role} must be a spawn index or a position (x, y[, yaw_deg]), got {endpoint!r}")
    yaw = np.radians(pose[2:3]) if len(pose) == 3 else None
    found = graph.nearest(pose[None, :2], yaw)
    off = float(found.distance_m[0])
    if off > MAX_SNAP_M:
        x0, y0, x1, y1 = (round(v) for v in graph.bounds)
        raise UserError(
            f"{role} position ({pose[0]:g}, {pose[1]:g}) is {off:.0f} m from the nearest lane of map "
            f"{graph.name!r} (lanes span x {x0}..{x1}, y {y0}..{y1}): give a point within {MAX_SNAP_M:g} m "
            "of a lane"
        )
    return _Place(int(found.lane[0]), float(found.s[0]))


def _search(graph: LaneGraph, origin: _Place, target: _Place) -> tuple[list[_Leg] | None, float]:
    """A* over lane entries. A state is (lane, s): the start place, or the entry (s=0) of a lane."""
    lengths = graph.lane_length_m
    lane_entry = graph.points[graph.lane_start[:-1]]
    goal_xy, _ = graph.lane_point(target.lane, target.s)
    heuristic = np.linalg.norm(lane_entry - goal_xy, axis=1)
    target_fraction = target.s / lengths[target.lane]
    start, goal = -1, -2  # node ids besides lane entries 0..L-1
    best = {start: 0.0}
    came_from: dict[int, tuple[int, _Leg]] = {}
    frontier = [(0.0, 0.0, start)]
    while frontier:
        _, cost, node = heapq.heappop(frontier)
        if node == goal:
            return _unwind(came_from, goal), cost
        if cost > best[node]:
            continue
        lane, s = (origin.lane, origin.s) if node == start else (node, 0.0)
        fraction = s / lengths[lane]
        moves: list[tuple[int, float, _Leg]] = []
        if lane == target.lane and target.s >= s:
            moves.append((goal, target.s - s, _Leg(lane, lane, fraction, target_fraction)))
        for j in graph.successors[lane]:
            moves.append((j, lengths[lane] - s, _Leg(lane, lane, fraction, 1.0)))
        if lengths[lane] - s >= MIN_LANE_CHANGE_M:
            for side in (graph.left_neighbor[lane], graph.right_neighbor[lane]):
                if side < 0:
                    continue
                side = int(side)
                remaining = lengths[side] * (1.0 - fraction) + LANE_CHANGE_COST_M
                for j in graph.successors[side]:
                    moves.append((j, remaining, _Leg(lane, side, fraction, 1.0)))
                room = (target_fraction - fraction) * lengths[lane]
                if side == target.lane and room >= MIN_LANE_CHANGE_M:
                    step = (target_fraction - fraction) * lengths[side] + LANE_CHANGE_COST_M
                    moves.append((goal, step, _Leg(lane, side, fraction, target_fraction)))
        for nxt, step, leg in moves:
            new_cost = cost + step
            if new_cost < best.get(nxt, math.inf):
                best[nxt] = new_cost
                came_from[nxt] = (node, leg)
                estimate = new_cost + (0.0 if nxt == goal else heuristic[nxt])
                heapq.heappush(frontier, (estimate, new_cost, nxt))
    return None, math.inf


def _unwind(came_from: dict[int, tuple[int, _Leg]], node: int) -> list[_Leg]:
    legs = []
    while node in came_from:
        node, leg = came_from[node]
        legs.append(leg)
    return legs[::-1]


def _leg_samples(graph: LaneGraph, leg: _Leg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (n,2), options (n,), lanes (n,) of one leg, at the lane's own point resolution."""
    lo, hi = graph.lane_start[leg.lane], graph.lane_start[leg.lane + 1]
    lane_s, length = graph.point_s[lo:hi], graph.lane_length_m[leg.lane]
    s0, s1 = leg.f0 * length, leg.f1 * length
    inner = lane_s[(lane_s > s0) & (lane_s < s1)]
    s = np.concatenate([[s0], inner, [s1]])
    xy = _interp_lane(graph, leg.lane, s)
    options = np.full(len(s), graph.lane_option[leg.lane], dtype=np.int8)
    lanes = np.full(len(s), leg.lane, dtype=np.int64)
    if leg.target == leg.lane:
        return xy, options, lanes
    # Lane change: blend from this lane into the target at the same fraction of both lanes' lengths.
    target_xy = _interp_lane(graph, leg.target, s / length * graph.lane_length_m[leg.target])
    span = min(LANE_CHANGE_LENGTH_M, s1 - s0)
    begin = (s0 + s1 - span) / 2
    u = np.clip((s - begin) / span, 0.0, 1.0)
    weight = u * u * (3.0 - 2.0 * u)
    xy = (1.0 - weight[:, None]) * xy + weight[:, None] * target_xy
    change = (
        RoadOption.CHANGELANELEFT
        if leg.target == graph.left_neighbor[leg.lane]
        else RoadOption.CHANGELANERIGHT
    )
    moving = (u > 0.0) & (u < 1.0)
    moving[:-1] |= moving[1:]  # the segment into the blend already leaves the lane centre
    options[moving] = change
    lanes[weight >= 0.5] = leg.target
    return xy, options, lanes


def _interp_lane(graph: LaneGraph, lane: int, s: np.ndarray) -> np.ndarray:
    lo, hi = graph.lane_start[lane], graph.lane_start[lane + 1]
    lane_s = graph.point_s[lo:hi]
    return np.stack(
        [np.interp(s, lane_s, graph.points[lo:hi, 0]), np.interp(s, lane_s, graph.points[lo:hi, 1])], 1
    )


def _assemble(graph: LaneGraph, legs: list[_Leg], cost: float) -> RoutePlan:
    """Concatenate the legs and resample the path at WAYPOINT_SPACING_M by arc length."""
    parts = [_leg_samples(graph, leg) for leg in legs]
    xy = np.concatenate([p[0] for p in parts])
    options = np.concatenate([p[1] for p in parts])
    lanes = np.concatenate([p[2] for p in parts])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-3])
    xy, options, lanes = xy[keep], options[keep], lanes[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    total = float(arc[-1])
    count = max(2, math.ceil(total / WAYPOINT_SPACING_M) + 1) if total > 0 else 1
    s = np.linspace(0.0, total, count)
    waypoints = np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=1)
    source = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 1)
    if count > 1:
        tangent = np.gradient(waypoints, axis=0)
        yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    else:  # start and goal coincide
        lane = legs[0].lane
        yaw = np.array([graph.lane_point(lane, legs[0].f0 * graph.lane_length_m[lane])[1]])
    length = float(np.linalg.norm(np.diff(waypoints, axis=0), axis=1).sum())
    return RoutePlan(
        waypoints=waypoints,
        yaw_rad=yaw,
        options=options[source],
        lanes=lanes[source],
        length_m=length,
        cost_m=cost,
    )
