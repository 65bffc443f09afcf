"""pedestrian_behind_parked_car: a walker steps out from behind a parked car into the ego's path (CARLA
ScenarioRunner's DynamicObjectCrossing, with a parked vehicle as the blocker).

The maps' roads have one lane each way and no parking lane, so the car stands on the oncoming lane at
the kerb on the ego's left (a background vehicle at rest, desired speed 0) and hides, from the ego's
side, the spot just beyond it where the walker, heedless, sets off from the far sidewalk across the
road. It is released so that it steps out past the car's inner side APPEAR_S before the ego (at its
speed) reaches its line: a driver braking then stops in time, one that does not brakes hits it.
Spots: mid-block on every straight stretch outside junctions with an oncoming lane beside it, the ego
starting 40-100 m before the crossing and its goal 20-100 m beyond (Town01, Town02, the grid towns).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.core.geometry import wrap_angle
from vlmrl.core.graph import LaneGraph
from vlmrl.maps import plan_route
from vlmrl.scenarios.base import Scenario, Spot
from vlmrl.scenarios.places import spawns_after, spawns_before

BEFORE_M = (40.0, 100.0)  # the ego's start, m before the walker's crossing line
AFTER_M = (20.0, 100.0)  # its goal, m beyond it
STRAIGHT_BEFORE_M = 25.0  # the ego's lane runs straight this far before the crossing line
STRAIGHT_AFTER_M = 8.0  # and this far beyond it
STRAIGHT_RAD = math.radians(8.0)  # "straight": no heading in that stretch turns further from the line's
ONCOMING_M = 0.5  # the oncoming lane's centre lies within this of a lane width to the left
PARKED_HALF_M = (2.396, 1.082)  # half length and width of the parked car (the fleet's first model)
PARKED_GAP_M = 1.0  # between the parked car's end and the walker's line
KERB_M = 1.0  # the walker starts and ends this far outside the road's edges
WALKER_SPEED_MS = 1.5  # a brisk walk (the top of the walkers' 1.0-1.6 m/s)
APPEAR_S = 2.2  # it steps out past the car's inner side this long before the ego reaches its line
WALKER_HALF_M = 0.3  # a walker's half width, for when it is in the ego's lane
EVENT_S = 4.0  # the event: it steps into the ego's lane less than this far ahead of the ego
WATCH_M = 20.0  # the walker is looked for on the ego's route this far around its line


class PedestrianBehindParkedCar(Scenario):
    """A walker steps out from behind a car parked across the road, into the ego's lane."""

    name = "pedestrian_behind_parked_car"
    summary = "a walker steps out from behind a parked car into the ego's lane"
    default_map = "grid_small"
    scripted_walkers = True

    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """The middle of each straight lane outside junctions with an oncoming lane, where a route fits.
        Spot.detail: the oncoming lane; actor_lanes/actor_s: the parked car's lane and place on it."""
        spots = []
        for lane in np.flatnonzero(graph.lane_junction < 0).tolist():
            length = float(graph.lane_length_m[lane])
            cross_s = min(max(length / 2.0, STRAIGHT_BEFORE_M), length - STRAIGHT_AFTER_M)
            if cross_s < STRAIGHT_BEFORE_M or not _straight(graph, lane, cross_s):
                continue
            line_xy, yaw = graph.lane_point(lane, cross_s)
            width = float(np.interp(cross_s, *_lane_profile(graph, lane)))
            oncoming = _oncoming(graph, line_xy, yaw, width)
            if oncoming is None:
                continue
            route = _route_past(graph, lane, cross_s, line_xy)
            if route is None:
                continue
            start, goal, event_m, length_m = route
            forward = np.array([math.cos(yaw), math.sin(yaw)])
            left = np.array([math.sin(yaw), -math.cos(yaw)])  # CARLA's frame: y points south
            park_xy = line_xy - (PARKED_GAP_M + PARKED_HALF_M[0]) * forward + width * left
            park_s = float(graph.nearest(park_xy).s[0])
            spots.append(
                Spot(
                    start=start,
                    goal=goal,
                    event_m=event_m,
                    actor_lanes=(oncoming,),
                    actor_s=park_s,
                    route_length_m=length_m,
                    detail=(lane,),
                )
            )
        return spots

    def start(self, env: Any, spot: Spot) -> PedestrianScript:
        """The script of one episode (parks the car at once)."""
        return PedestrianScript(env, spot)


class PedestrianScript:
    """Parks the car at the start; releases the walker on time; watches it enter the ego's lane."""

    def __init__(self, env: Any, spot: Spot) -> None:
        graph = env.graph
        (oncoming,) = spot.actor_lanes
        (lane,) = spot.detail
        self.spot = spot
        self.parked_id = env.sim.add_vehicle([oncoming], spot.actor_s, speed_ms=0.0, desired_speed_ms=0.0)
        line_xy, yaw = _route_pose(env.route.waypoints, spot.event_m)
        ego_width = float(np.interp(graph.nearest(line_xy).s[0], *_lane_profile(graph, lane)))
        far_width = float(graph.point_width[graph.lane_start[oncoming]])
        left = np.array([math.sin(yaw), -math.cos(yaw)])
        start_m = ego_width / 2.0 + far_width + KERB_M  # the walker's start, left of the ego's centre line
        end_m = ego_width / 2.0 + KERB_M  # its end, right of it
        self.path = np.stack([line_xy + start_m * left, line_xy - end_m * left])  # float64 (2,2) m
        # From its start to past the inner side of the car (which stands on the oncoming lane's centre).
        appear_m = start_m - (ego_width / 2.0 + far_width / 2.0 - PARKED_HALF_M[1])
        self.to_appear_s = appear_m / WALKER_SPEED_MS
        self.lane_half_m = ego_width / 2.0 + WALKER_HALF_M
        self.walker_id: int | None = None
        self.released_at_s: float | None = None
        self.release_speed_ms: float | None = None
        self.ego_to_line_m: float | None = None  # the ego front's distance to the walker's line then
        self.event_at_s: float | None = None
        self.gap_m: float | None = None  # the ego front's distance to the walker when it entered the lane
        self.ego_speed_ms: float | None = None  # the ego's speed then

    def update(self, env: Any) -> None:
        """Release the walker once; then note when it steps into the ego's lane ahead of the ego."""
        snap = env.snapshot
        ego_front_m = env.ego_front_m
        if self.walker_id is None:
            to_line = self.spot.event_m - ego_front_m
            speed = env.timing_speed_ms
            if to_line <= speed * (self.to_appear_s + APPEAR_S):
                self.walker_id = env.sim.add_crossing_walker(self.path, speed_ms=WALKER_SPEED_MS)
                self.released_at_s = float(snap.time_s)
                self.release_speed_ms = speed
                self.ego_to_line_m = float(to_line)
            return
        if self.event_at_s is not None:
            return
        where = np.flatnonzero(snap.walker_ids == self.walker_id)
        along, off = env.route_position(snap.walker_xy[int(where[0])], self.spot.event_m, WATCH_M)
        if off <= self.lane_half_m:
            gap = along - WALKER_HALF_M - ego_front_m
            assert self.release_speed_ms is not None  # set with walker_id
            if 0.0 < gap <= self.release_speed_ms * EVENT_S:
                self.event_at_s = float(snap.time_s)
                self.gap_m = float(gap)
                self.ego_speed_ms = float(snap.ego_speed_ms)

    def outcome(self) -> dict[str, Any]:
        """Released, event (the walker stepped into the ego's lane ahead of it, less than EVENT_S away at
        the ego's speed), the distances and speeds then."""
        return {
            "released": self.walker_id is not None,
            "event": self.event_at_s is not None,
            "released_at_s": self.released_at_s,
            "ego_to_line_m": self.ego_to_line_m,
            "event_at_s": self.event_at_s,
            "gap_m": self.gap_m,
            "ego_speed_ms": self.ego_speed_ms,
            "walker_id": self.walker_id,
        }


def _route_pose(waypoints: np.ndarray, along_m: float) -> tuple[np.ndarray, float]:
    """Position (2,) m and heading rad at along_m metres along a route's waypoints (K,2)."""
    steps = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    k = min(int(np.searchsorted(np.cumsum(steps), along_m)), len(steps) - 1)
    before = float(steps[:k].sum())
    direction = (waypoints[k + 1] - waypoints[k]) / max(float(steps[k]), 1e-9)
    return waypoints[k] + (along_m - before) * direction, math.atan2(direction[1], direction[0])


def _lane_profile(graph: LaneGraph, lane: int) -> tuple[np.ndarray, np.ndarray]:
    """(s m, width m) of a lane's points."""
    points = slice(graph.lane_start[lane], graph.lane_start[lane + 1])
    return graph.point_s[points], graph.point_width[points]


def _straight(graph: LaneGraph, lane: int, cross_s: float) -> bool:
    """Whether the lane's heading stays within STRAIGHT_RAD of its heading at cross_s around it."""
    points = slice(graph.lane_start[lane], graph.lane_start[lane + 1])
    s, yaw = graph.point_s[points], graph.point_yaw[points]
    near = (s >= cross_s - STRAIGHT_BEFORE_M) & (s <= cross_s + STRAIGHT_AFTER_M)
    _, at = graph.lane_point(lane, cross_s)
    return bool(np.all(np.abs(wrap_angle(yaw[near] - at)) <= STRAIGHT_RAD))


def _oncoming(graph: LaneGraph, xy: np.ndarray, yaw: float, width: float) -> int | None:
    """The lane outside junctions running the other way a lane width to the left of (xy, yaw), on a road
    of one lane each way (no lane beyond either), or None."""
    left = np.array([math.sin(yaw), -math.cos(yaw)])
    found = graph.nearest(xy + width * left, np.array([yaw + math.pi]))
    lane = int(found.lane[0])
    heading = float(graph.point_yaw[found.point[0]])
    if found.distance_m[0] > ONCOMING_M or graph.lane_junction[lane] >= 0 or math.cos(heading - yaw) > -0.95:
        return None
    beyond = graph.nearest(np.stack([xy + 2.0 * width * left, xy - width * left])).distance_m
    return lane if bool(np.all(beyond > width / 2.0)) else None


def _route_past(
    graph: LaneGraph, lane: int, s: float, xy: np.ndarray
) -> tuple[int, int, float, float] | None:
    """(start, goal, m along the route to xy, route length m) of the nearest spawn points from BEFORE_M
    before s on `lane` (at xy) to AFTER_M beyond it whose shortest route drives through it, or None."""
    on_lane = np.flatnonzero(graph.spawn_lane == lane)
    rest = float(graph.lane_length_m[lane]) - s
    before = [(s - float(graph.spawn_s[i]), int(i)) for i in on_lane]
    before += [(d + s, i) for d, i in spawns_before(graph, lane, BEFORE_M[0] - s, BEFORE_M[1] - s)]
    after = [(float(graph.spawn_s[i]) - s, int(i)) for i in on_lane]
    after += [(d + rest, i) for d, i in spawns_after(graph, lane, AFTER_M[0] - rest, AFTER_M[1] - rest)]
    goals = sorted(g for g in after if AFTER_M[0] <= g[0] <= AFTER_M[1])
    for _, start in sorted(b for b in before if BEFORE_M[0] <= b[0] <= BEFORE_M[1]):
        for _, goal in goals:
            try:
                plan = plan_route(graph, start, goal)
            except UserError:
                continue
            mine = np.flatnonzero(plan.lanes == lane)
            if not mine.size:
                continue
            k = mine[np.argmin(np.linalg.norm(plan.waypoints[mine] - xy, axis=1))]
            along = float(np.linalg.norm(np.diff(plan.waypoints[: k + 1], axis=0), axis=1).sum())
            if BEFORE_M[0] <= along <= BEFORE_M[1] and plan.length_m - along >= AFTER_M[0]:
                return start, goal, along, plan.length_m
    return None
