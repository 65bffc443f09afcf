"""cut_in: a car from a merging lane cuts in just ahead of the ego (CARLA ScenarioRunner's CutIn, as a merge).

The embedded simulator's background cars follow lanes and never change lanes, so the cut-in happens where
two lanes merge: the ego drives straight through a junction while the car, released from the side road
when the ego is about to arrive, turns right into the ego's exit lane a second or two ahead of it.
Spots: every junction where a right turn merges into a straight connector, the ego starting 35-100 m
before the junction and its goal 30-100 m beyond (grid_small, grid_large, multilane, Town01, Town02).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmrl.core.graph import LaneGraph
from vlmrl.maps.codes import RoadOption
from vlmrl.scenarios.base import Scenario, Spot
from vlmrl.scenarios.places import route_distance_to, route_through

BEFORE_M = (35.0, 100.0)  # the ego's start, m before its junction connector
AFTER_M = (30.0, 100.0)  # its goal, m beyond the merge lane's end
ACTOR_LEAD_M = 15.0  # the car is placed this far (centre) before its connector, or at its lane's start
ACTOR_SPEED_MS = 6.0  # its speed when released
ACTOR_ETA_SPEED_MS = 5.0  # its mean speed to the merge point, slowed by the turn (for the trigger)
LEAD_S = 1.5  # the car should reach the merge point this long before the ego
WATCH_M = 40.0  # the car is looked for on the ego's route this far around the merge point
ON_LANE_M = 1.0  # a car this close to the route's centre line drives in the ego's lane


class CutIn(Scenario):
    """A car merges into the ego's lane just ahead of it."""

    name = "cut_in"
    summary = "a car from a merging lane cuts in just ahead of the ego"
    default_map = "grid_small"

    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """Each merge of a right turn into a straight connector, with an ego route through the straight one."""
        spots = []
        option = graph.lane_option
        for straight in np.flatnonzero((graph.lane_junction >= 0) & (option == RoadOption.STRAIGHT)):
            for merge in graph.successors[int(straight)]:
                for turn in graph.predecessors[merge]:
                    if turn == straight or option[turn] != RoadOption.RIGHT:
                        continue
                    side = [p for p in graph.predecessors[turn] if graph.lane_junction[p] < 0]
                    route = route_through(graph, (int(straight), int(merge)), BEFORE_M, AFTER_M)
                    if not side or route is None:
                        continue
                    start, goal, plan = route
                    s = max(float(graph.lane_length_m[side[0]]) - ACTOR_LEAD_M, 0.0)
                    spots.append(
                        Spot(
                            start=start,
                            goal=goal,
                            event_m=route_distance_to(plan, merge),
                            actor_lanes=(side[0], int(turn), int(merge)),
                            actor_s=s,
                            route_length_m=plan.length_m,
                        )
                    )
        return spots

    def start(self, env: Any, spot: Spot) -> CutInScript:
        """The script of one episode."""
        return CutInScript(env, spot)


class CutInScript:
    """Releases the car when the ego's arrival at the merge is LEAD_S behind the car's; watches the gap."""

    def __init__(self, env: Any, spot: Spot) -> None:
        graph = env.graph
        side, turn, _ = spot.actor_lanes
        to_merge_m = float(graph.lane_length_m[side]) - spot.actor_s + float(graph.lane_length_m[turn])
        self.spot = spot
        self.eta_s = to_merge_m / ACTOR_ETA_SPEED_MS
        self.actor_id: int | None = None
        self.released_at_s: float | None = None
        self.ego_to_merge_m: float | None = None  # the ego's distance to the merge point at the release
        self.min_gap_m = float("inf")  # closest bumper gap while the car is in the ego's lane ahead
        self.event_at_s: float | None = None

    def update(self, env: Any) -> None:
        """Release the car once, then measure the gap while it drives in the ego's lane ahead."""
        snap = env.snapshot
        ego_front_m = env.ego_front_m
        if self.actor_id is None:
            to_merge = self.spot.event_m - ego_front_m
            if to_merge <= env.timing_speed_ms * (self.eta_s + LEAD_S):
                self.actor_id = env.sim.add_vehicle(
                    list(self.spot.actor_lanes), self.spot.actor_s, speed_ms=ACTOR_SPEED_MS
                )
                self.released_at_s = float(snap.time_s)
                self.ego_to_merge_m = float(to_merge)
            return
        where = np.flatnonzero(snap.actor_ids == self.actor_id)
        if not where.size:
            return
        k = int(where[0])
        along, off = env.route_position(snap.actor_xy[k], self.spot.event_m, WATCH_M)
        rear_m = along - float(snap.actor_extent[k, 0])
        if off <= ON_LANE_M and along > self.spot.event_m and rear_m > ego_front_m:
            self.min_gap_m = min(self.min_gap_m, rear_m - ego_front_m)
            if self.event_at_s is None:
                self.event_at_s = float(snap.time_s)

    def outcome(self) -> dict[str, Any]:
        """Released, event (the car merged into the ego's lane ahead of it: a driver that does not yield
        meets it a few metres ahead, one that yields further), the closest bumper gap after that, times."""
        return {
            "released": self.actor_id is not None,
            "event": self.event_at_s is not None,
            "released_at_s": self.released_at_s,
            "ego_to_merge_m": self.ego_to_merge_m,
            "event_at_s": self.event_at_s,
            "min_gap_m": self.min_gap_m if np.isfinite(self.min_gap_m) else None,
        }
