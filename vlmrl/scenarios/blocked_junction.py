"""blocked_junction: a car pulls into the junction across the ego's path, stops there as if for the ego,
and drives on a few seconds after the ego has come up to it.

This is the crash left on Town02 once queues were handled: an `angle` collision with a car that had
stopped across the junction for the ego (docs/results, "A narrow CLG window on Town02"). The car enters on
a connector that crosses the ego's at CROSSING_ANGLE_DEG or more, at CAR_SPEED_MS, released when it would
reach the crossing point LEAD_S before the ego; it brakes (as hard as the traffic can) so that it stands
with its centre on the ego's path. A car placed standing there from the start is no test: the shipped
Town02 policy stopped for it in 30 of 30 episodes. The car drives on (its own way) WAIT_S after the ego's
front first came within REACHED_GAP_M of its near side, or RELEASE_BY_S into the episode at the latest.
Spots: every connector the ego can drive with such a crossing connector, the ego starting 30-80 m before
the junction (grid_small, grid_large, multilane, Town01, Town02).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from vlmrl.core.geometry import wrap_angle
from vlmrl.core.graph import LaneGraph
from vlmrl.scenarios.base import Scenario, Spot
from vlmrl.scenarios.places import crossing_connectors, route_distance_to, route_through
from vlmrl.scenarios.waiting import StandingCar

BEFORE_M = (30.0, 80.0)  # the ego's start, m before its connector
AFTER_M = (20.0, 100.0)  # its goal, m beyond the connector
CROSSING_ANGLE_DEG = 45.0  # the car's connector crosses the ego's at least this steeply
CAR_ON_LINE_M = 0.5  # the car is placed this far into its connector
CAR_SPEED_MS = 25.0 / 3.6  # its speed when placed
LEAD_S = 1.5  # it should reach the crossing point this long before the ego
REACHED_GAP_M = 15.0  # the ego has come up to the car once its front is this close to the car's near side
WAIT_S = 6.0  # the car drives on this long after that
RELEASE_BY_S = 25.0  # or this long into the episode, whichever comes first
ON_PATH_M = 2.0  # the car stands across the ego's path when its centre is this close to the crossing point
STOPPED_MS = 0.05  # the car stands below this speed
WATCH_M = 20.0  # the car is looked for on the ego's route this far around the crossing point


class Crossing(NamedTuple):
    """Where two connectors' centre lines come closest."""

    car_s_m: float  # m along the car's connector
    ego_s_m: float  # m along the ego's
    angle_rad: float  # between their headings there, in [0, pi]
    xy: np.ndarray  # (2,) m, the car's centre-line point there


def crossing_point(graph: LaneGraph, car_lane: int, ego_lane: int) -> Crossing:
    """Where car_lane's centre line comes closest to ego_lane's."""
    car_first, ego_first = int(graph.lane_start[car_lane]), int(graph.lane_start[ego_lane])
    gaps = np.linalg.norm(graph.lane_points(car_lane)[:, None, :] - graph.lane_points(ego_lane)[None], axis=2)
    on_car, on_ego = (int(i) for i in np.unravel_index(int(np.argmin(gaps)), gaps.shape))
    car_point, ego_point = car_first + on_car, ego_first + on_ego
    return Crossing(
        car_s_m=float(graph.point_s[car_point]),
        ego_s_m=float(graph.point_s[ego_point]),
        angle_rad=abs(float(wrap_angle(graph.point_yaw[car_point] - graph.point_yaw[ego_point]))),
        xy=graph.points[car_point],
    )


class BlockedJunction(Scenario):
    """A car pulls in across the ego's path in a junction, stops, and drives on once the ego has waited."""

    name = "blocked_junction"
    summary = (
        "a car pulls into the junction across the ego's path, stops there, and drives on a few seconds later"
    )
    default_map = "grid_small"

    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """Each ego connector with a steeply crossing connector (the first by index) and a route through."""
        crossing = crossing_connectors(graph)
        spots = []
        for ego_lane in sorted(crossing):
            car = self._crossing_car(graph, ego_lane, crossing[ego_lane])
            if car is None or not graph.successors[ego_lane]:
                continue
            car_lane, ego_s = car
            route = route_through(graph, (ego_lane, graph.successors[ego_lane][0]), BEFORE_M, AFTER_M)
            if route is None:
                continue
            start, goal, plan = route
            spots.append(
                Spot(
                    start=start,
                    goal=goal,
                    event_m=route_distance_to(plan, ego_lane) + ego_s,
                    actor_lanes=(car_lane, *graph.successors[car_lane][:1]),
                    actor_s=CAR_ON_LINE_M,
                    route_length_m=plan.length_m,
                    detail=(ego_lane,),
                )
            )
        return spots

    @staticmethod
    def _crossing_car(graph: LaneGraph, ego_lane: int, candidates: list[int]) -> tuple[int, float] | None:
        """(connector, m along the ego's where it crosses) of the first crossing candidate that crosses the
        ego's path at CROSSING_ANGLE_DEG or more, far enough into its connector to be placed before it;
        None if there is none."""
        steep = np.radians(CROSSING_ANGLE_DEG)
        for lane in sorted(candidates):
            cross = crossing_point(graph, lane, ego_lane)
            if (
                steep <= cross.angle_rad <= np.pi - steep
                and cross.car_s_m > CAR_ON_LINE_M
                and cross.ego_s_m > 0
            ):
                return lane, cross.ego_s_m
        return None

    def start(self, env: Any, spot: Spot) -> BlockedJunctionScript:
        """The script of one episode."""
        return BlockedJunctionScript(env, spot)


class BlockedJunctionScript:
    """Releases the car in time to cut across the ego's path, stops it there, measures how the ego comes up
    to it and lets it drive on."""

    def __init__(self, env: Any, spot: Spot) -> None:
        self.spot = spot
        cross = crossing_point(env.graph, spot.actor_lanes[0], spot.detail[0])
        self.crossing_xy = cross.xy
        self.car_eta_s = (cross.car_s_m - spot.actor_s) / CAR_SPEED_MS
        self.route_yaw_rad = env.route_yaw_rad_at(spot.event_m)
        self.car_decel_ms2 = float(env.sim.traffic.idm.max_decel_ms2)
        drive_on_ms = float(env.sim.traffic.params.speed_limit_ms)
        self.car = StandingCar(drive_on_ms, REACHED_GAP_M, WAIT_S, RELEASE_BY_S)  # from its stop on
        self.car_id: int | None = None
        self.released_at_s: float | None = None
        self.stopped_at_s: float | None = None
        self.stop_off_crossing_m: float | None = None  # how far its centre stood from the crossing point
        self.stop_gap_m: float | None = None  # the ego's gap to the car's near side when the car stood
        self.stop_speed_kmh: float | None = None  # the ego's speed then

    def update(self, env: Any) -> None:
        """Release the car on time, brake it onto the ego's path, then watch the gap until it drives on."""
        if self.car_id is None:
            self._release(env)
            return
        snap = env.snapshot
        where = np.flatnonzero(snap.actor_ids == self.car_id)
        if not self.car.standing or not where.size:
            return
        k = int(where[0])
        if self.stopped_at_s is None:
            speed = float(snap.actor_speed_ms[k])
            to_crossing_m = float(np.linalg.norm(snap.actor_xy[k] - self.crossing_xy))
            if to_crossing_m <= speed * speed / (2.0 * self.car_decel_ms2):  # its braking distance
                env.sim.set_desired_speed(self.car_id, 0.0)
            if speed > STOPPED_MS:
                return
            self.stopped_at_s = float(snap.time_s)
            self.stop_off_crossing_m = to_crossing_m
        along, _ = env.route_position(snap.actor_xy[k], self.spot.event_m, WATCH_M)
        gap_m = float(along - self._half_depth_m(snap, k) - env.ego_front_m)
        if self.stop_gap_m is None:
            self.stop_gap_m = gap_m
            self.stop_speed_kmh = float(snap.ego_speed_ms) * 3.6
        self.car.update(env, self.car_id, gap_m)

    def _release(self, env: Any) -> None:
        """Place the car on its connector once the ego, at its speed now, is LEAD_S behind it at the crossing."""
        ego_front_m = env.ego_front_m
        if ego_front_m > self.spot.event_m:  # the ego is past the crossing: too late
            return
        if self.spot.event_m - ego_front_m <= env.timing_speed_ms * (self.car_eta_s + LEAD_S):
            self.car_id = env.sim.add_vehicle(
                list(self.spot.actor_lanes), self.spot.actor_s, speed_ms=CAR_SPEED_MS
            )
            self.released_at_s = float(env.snapshot.time_s)

    def _half_depth_m(self, snap: Any, k: int) -> float:
        """How far the car's body reaches back along the ego's route from its centre (m): its half length
        and half width seen at the angle between its heading and the route's at the crossing point."""
        relative = wrap_angle(float(snap.actor_yaw_rad[k]) - self.route_yaw_rad)
        half_length, half_width = (float(v) for v in snap.actor_extent[k])
        return float(half_length * abs(np.cos(relative)) + half_width * abs(np.sin(relative)))

    def outcome(self) -> dict[str, Any]:
        """Released, event (the car stood across the ego's path ahead of it: traffic may stop it short), the
        ego's gap and speed when it stopped and when it came within REACHED_GAP_M, the closest gap while it
        stood (about 0 or below: the ego ran into it), and the times."""
        across = self.stop_off_crossing_m is not None and self.stop_off_crossing_m <= ON_PATH_M
        return {
            "released": self.car_id is not None,
            "event": across and self.stop_gap_m is not None and self.stop_gap_m > 0.0,
            "released_at_s": self.released_at_s,
            "stopped_at_s": self.stopped_at_s,
            "stop_off_crossing_m": self.stop_off_crossing_m,
            "stop_gap_m": self.stop_gap_m,
            "stop_speed_kmh": self.stop_speed_kmh,
            **self.car.outcome(),
        }
