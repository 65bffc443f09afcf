"""queue_ahead: a car stands in the ego's lane ahead, the end of a queue, and drives on a few seconds after
the ego has come up behind it (like CARLA ScenarioRunner's FollowLeadingVehicle, whose leader stops and
then drives on).

This is the crash the CLG reward is there to prevent: a policy paid for speed runs into the back of a
standing car (docs/results, "what its test crashes look like"). The car stands CAR_S_M along a lane
outside any junction; the ego starts 20-60 m before that lane, so it meets the car at speed. The car
drives on (along the ego's route) WAIT_S after the ego's front first came within REACHED_GAP_M of its
back, or RELEASE_BY_S into the episode at the latest (the simulator removes a car that stands 30 s).
Spots: every such lane at least MIN_LANE_M long (grid_small, grid_large, multilane, Town01, Town02).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmrl.core.graph import LaneGraph
from vlmrl.scenarios.base import Scenario, Spot
from vlmrl.scenarios.places import driven_lanes, route_distance_to, route_through
from vlmrl.scenarios.waiting import StandingCar

BEFORE_M = (20.0, 60.0)  # the ego's start, m before the car's lane
AFTER_M = (20.0, 100.0)  # its goal, m beyond the car's lane
MIN_LANE_M = 40.0  # the car's lane is at least this long, so it stands clear of junctions
CAR_S_M = 25.0  # the car's centre stands this far along its lane
REACHED_GAP_M = 10.0  # the ego has come up behind the car once its bumper gap is this small
WAIT_S = 6.0  # the car drives on this long after that
RELEASE_BY_S = 25.0  # or this long into the episode, whichever comes first
WATCH_M = 40.0  # the car is looked for on the ego's route this far around its standing place


class QueueAhead(Scenario):
    """A car stands in the ego's lane ahead and drives on once the ego has waited behind it."""

    name = "queue_ahead"
    summary = "a car stands in the ego's lane ahead (the end of a queue) and drives on a few seconds later"
    default_map = "grid_small"

    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """Each lane outside junctions long enough to stand in, with an ego route through it."""
        spots = []
        long_enough = (graph.lane_junction < 0) & (graph.lane_length_m >= MIN_LANE_M)
        for lane in np.flatnonzero(long_enough).tolist():
            route = route_through(graph, (lane,), BEFORE_M, AFTER_M)
            if route is None:
                continue
            start, goal, plan = route
            driven = driven_lanes(plan)
            spots.append(
                Spot(
                    start=start,
                    goal=goal,
                    event_m=route_distance_to(plan, lane) + CAR_S_M,
                    actor_lanes=tuple(driven[driven.index(lane) :]),  # it drives on along the ego's route
                    actor_s=CAR_S_M,
                    route_length_m=plan.length_m,
                )
            )
        return spots

    def start(self, env: Any, spot: Spot) -> QueueScript:
        """The script of one episode: the car is placed standing at once."""
        return QueueScript(env, spot)


class QueueScript:
    """Places the standing car, watches the ego come up behind it and lets the car drive on."""

    def __init__(self, env: Any, spot: Spot) -> None:
        self.spot = spot
        self.car_id = env.sim.add_vehicle(
            list(spot.actor_lanes), spot.actor_s, speed_ms=0.0, desired_speed_ms=0.0
        )
        drive_on_ms = float(env.sim.traffic.params.speed_limit_ms)
        self.car = StandingCar(drive_on_ms, REACHED_GAP_M, WAIT_S, RELEASE_BY_S)

    def update(self, env: Any) -> None:
        """Measure the bumper gap while the car stands; it drives on WAIT_S after the ego came up (or by
        RELEASE_BY_S)."""
        snap = env.snapshot
        where = np.flatnonzero(snap.actor_ids == self.car_id)
        if not self.car.standing or not where.size:
            return
        k = int(where[0])
        along, _ = env.route_position(snap.actor_xy[k], self.spot.event_m, WATCH_M)
        self.car.update(env, self.car_id, along - float(snap.actor_extent[k, 0]) - env.ego_front_m)

    def outcome(self) -> dict[str, Any]:
        """Released (the car was placed), event (the ego came up behind it while it stood), the ego's speed
        then, the closest bumper gap while it stood (about 0 or below: the ego ran into it), and the times."""
        return {"released": True, "event": self.car.reached_at_s is not None, **self.car.outcome()}
