"""red_light_runner: a car crosses the junction against its red light while the ego has green (CARLA
ScenarioRunner's OppositeVehicleRunningRedLight, on a crossing approach).

As ScenarioRunner sets the ego's light green, the script shifts the junction's light cycle at the start
so that the ego's group turns green about 4 s before the ego would reach its line at 23 km/h (and so
for every other junction with lights on its route). The runner
is put on its red approach's connector, at the stop line, at the speed limit, when it would reach the
ego's path LEAD_S before the ego: it ignores the line (it is past it) and holds no junction grant, so it
does not stop for the ego either. Spots: every straight connector with a light, crossed by a connector
(straight or turning) whose light is in another group of the junction, the ego starting 60-150 m before
its line (a straight runner where there is one, else a turning one: at CARLA's T-junctions the side
road's connectors all turn, and its left turn crosses the near straight lane). grid_small, grid_large,
multilane, Town01 and Town02 host it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmrl.core.graph import LaneGraph
from vlmrl.core.world import SignalState
from vlmrl.maps.codes import RoadOption
from vlmrl.scenarios.base import Scenario, Spot
from vlmrl.scenarios.places import crossing_connectors, route_distance_to, route_through

BEFORE_M = (60.0, 150.0)  # the ego's start, m before its stop line
AFTER_M = (30.0, 100.0)  # its goal, m beyond the junction
NOMINAL_SPEED_MS = 6.5  # the ego's expected mean speed to its line (the autopilot's cruise, less the start)
GREEN_BEFORE_S = 4.0  # the ego's light turns green this long before its expected arrival
RUNNER_SPEED_MS = 25.0 / 3.6  # the runner's speed at its stop line
RUNNER_ON_LINE_M = 0.5  # it is placed this far past its line
LEAD_S = 1.5  # it should reach the ego's path this long before the ego


class RedLightRunner(Scenario):
    """A car runs its red light across the ego's green."""

    name = "red_light_runner"
    summary = "a car crosses the junction against its red light while the ego has green"
    default_map = "grid_large"
    traffic_lights = "observe"

    def find_spots(self, graph: LaneGraph) -> list[Spot]:
        """Each (straight ego connector, crossing runner connector) with lights of different groups."""
        light = np.full(graph.n_lanes, -1, dtype=np.int64)
        light[graph.signal_lanes[:, 1]] = graph.signal_lanes[:, 0]
        straight = graph.lane_option == RoadOption.STRAIGHT
        crossing = crossing_connectors(graph)
        spots = []
        for ego_lane in np.flatnonzero(straight & (light >= 0)).tolist():
            group = graph.signal_group[light[ego_lane]]
            # Paths that cross the ego's under a light of another group, straight ones first.
            runners = sorted(
                (
                    c
                    for c in crossing.get(ego_lane, [])
                    if light[c] >= 0 and graph.signal_group[light[c]] != group
                ),
                key=lambda c: (not straight[c], c),
            )
            if not runners or not graph.successors[ego_lane]:
                continue
            route = route_through(graph, (ego_lane, graph.successors[ego_lane][0]), BEFORE_M, AFTER_M)
            if route is None:
                continue
            start, goal, plan = route
            runner = runners[0]
            spots.append(
                Spot(
                    start=start,
                    goal=goal,
                    event_m=route_distance_to(plan, ego_lane),
                    actor_lanes=(runner, *graph.successors[runner][:1]),
                    actor_s=RUNNER_ON_LINE_M,
                    route_length_m=plan.length_m,
                    detail=(int(light[ego_lane]), int(light[runner]), ego_lane),
                )
            )
        return spots

    def start(self, env: Any, spot: Spot) -> RedLightRunnerScript:
        """The script of one episode (times the ego's light first)."""
        return RedLightRunnerScript(env, spot)


class RedLightRunnerScript:
    """Times the junction's lights for the ego, then releases the runner at its red line."""

    def __init__(self, env: Any, spot: Spot) -> None:
        self.spot = spot
        self.ego_light, self.runner_light, ego_lane = spot.detail
        graph = env.graph
        runner_xy = graph.lane_points(spot.actor_lanes[0])
        ego_xy = graph.lane_points(ego_lane)
        gaps = np.linalg.norm(runner_xy[:, None, :] - ego_xy[None, :, :], axis=2)
        on_runner, on_ego = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
        self.cross_m = spot.event_m + float(graph.point_s[graph.lane_start[ego_lane] + on_ego])
        self.runner_eta_s = float(graph.point_s[graph.lane_start[spot.actor_lanes[0]] + on_runner]) / (
            RUNNER_SPEED_MS
        )
        self._time_lights(env)
        self.actor_id: int | None = None
        self.released_at_s: float | None = None
        self.runner_state: int | None = None  # the runner's light when it entered the junction
        self.ego_state: int | None = None  # the ego's light then

    @staticmethod
    def _time_lights(env: Any) -> None:
        """Shift the cycle of each junction with lights on the ego's route so that the light of its
        connector turns green GREEN_BEFORE_S before the ego's expected arrival (a light on the way would
        otherwise hold it for up to a whole cycle)."""
        graph, plan = env.graph, env.route
        light = dict(zip(graph.signal_lanes[:, 1].tolist(), graph.signal_lanes[:, 0].tolist(), strict=True))
        now_s = float(env.snapshot.time_s)
        for lane in dict.fromkeys(plan.lanes.tolist()):
            if lane in light:
                arrival_s = now_s + route_distance_to(plan, lane) / NOMINAL_SPEED_MS
                env.sim.set_light_green_at(light[lane], arrival_s - GREEN_BEFORE_S)

    def update(self, env: Any) -> None:
        """Release the runner once the ego, on green, is about LEAD_S behind it at the crossing point."""
        if self.actor_id is not None:
            return
        snap = env.snapshot
        ego_front_m = env.ego_front_m
        if ego_front_m > self.spot.event_m:  # the ego is in the junction: too late for a runner
            return
        if self.cross_m - ego_front_m <= env.timing_speed_ms * (self.runner_eta_s + LEAD_S):
            self.actor_id = env.sim.add_vehicle(
                list(self.spot.actor_lanes), self.spot.actor_s, speed_ms=RUNNER_SPEED_MS
            )
            self.released_at_s = float(snap.time_s)
            self.runner_state = int(snap.signals[self.runner_light])
            self.ego_state = int(snap.signals[self.ego_light])

    def outcome(self) -> dict[str, Any]:
        """Released, event (the runner entered on red while the ego's light was green), the lights then."""
        return {
            "released": self.actor_id is not None,
            "event": self.runner_state == SignalState.RED and self.ego_state == SignalState.GREEN,
            "released_at_s": self.released_at_s,
            "runner_light": None
            if self.runner_state is None
            else SignalState(self.runner_state).name.lower(),
            "ego_light": None if self.ego_state is None else SignalState(self.ego_state).name.lower(),
        }
