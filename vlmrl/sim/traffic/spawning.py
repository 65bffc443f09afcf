"""Vehicles entering the world: at a chosen route and position, or at a random free spawn point."""

from __future__ import annotations

import numpy as np

from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.fleet import FLEET_EXTENTS, Fleet
from vlmrl.sim.traffic.interface import Obstacle, TrafficParams
from vlmrl.sim.traffic.paths import find_next_crossing, set_route

# Tried when no spawn point is free at TrafficParams.spawn_clearance_m (and the ego distance asked for):
FALLBACK_CLEARANCE_M = 10.0
FALLBACK_EGO_DISTANCE_M = 20.0  # the ego distance is capped at this


class Spawner:
    """The map's spawn points (those from which a vehicle can drive forever) and the vehicle id counter."""

    def __init__(
        self, table: LaneTable, spawn_lane: np.ndarray, spawn_s: np.ndarray, params: TrafficParams
    ) -> None:
        self.table = table
        self.params = params
        usable = table.live[spawn_lane]
        if not usable.any():
            usable = np.ones(len(spawn_lane), dtype=bool)
        self.lane = np.asarray(spawn_lane, dtype=np.int64)[usable]  # int64 (M,)
        self.s = np.asarray(spawn_s, dtype=np.float64)[usable]  # float64 (M,) m along the lane
        self.xy, _ = table.pose(self.lane, self.s)  # float64 (M,2) m
        self.next_id = 1

    def place(
        self,
        fleet: Fleet,
        slot: int,
        route: list[int],
        s: float,
        speed_ms: float,
        desired_ms: float,
        rng: np.random.Generator,
    ) -> int:
        """Put a new vehicle in `slot` on the lane route (then extended at random) at s m along its first
        lane; returns its id."""
        fleet.clear(slot)
        fleet.ids[slot] = self.next_id
        self.next_id += 1
        fleet.active[slot] = True
        set_route(fleet, self.table, slot, route, rng)
        fleet.s[slot] = s
        fleet.speed[slot] = speed_ms
        fleet.desired[slot] = desired_ms
        fleet.xy[slot], fleet.yaw[slot] = self.table.pose(np.array(route[0]), np.array(s))
        find_next_crossing(fleet, self.table, slot)
        return int(fleet.ids[slot])

    def spawn(
        self,
        fleet: Fleet,
        slot: int,
        rng: np.random.Generator,
        ego_xy: np.ndarray | None,
        ego_distance_m: float,
    ) -> bool:
        """Put a new vehicle in `slot` at a random free spawn point, at rest, with a random desired speed
        and size; False (the slot left empty) if no spawn point is free even with the fallback clearances."""
        fleet.clear(slot)
        others = fleet.xy[fleet.active]
        for clearance, ego_dist in (
            (self.params.spawn_clearance_m, ego_distance_m),
            (FALLBACK_CLEARANCE_M, min(ego_distance_m, FALLBACK_EGO_DISTANCE_M)),
        ):
            free = np.ones(len(self.xy), dtype=bool)
            if len(others):
                d2 = ((self.xy[:, None, :] - others[None, :, :]) ** 2).sum(-1)
                free &= d2.min(axis=1) > clearance * clearance
            if ego_xy is not None:
                free &= ((self.xy - ego_xy) ** 2).sum(-1) > ego_dist * ego_dist
            if free.any():
                break
        else:
            return False
        choice = int(rng.choice(free.nonzero()[0]))
        low, high = self.params.desired_speed_range
        desired = self.params.speed_limit_ms * rng.uniform(low, high)
        self.place(fleet, slot, [int(self.lane[choice])], float(self.s[choice]), 0.0, desired, rng)
        fleet.extent[slot] = FLEET_EXTENTS[rng.integers(len(FLEET_EXTENTS))]
        return True

    def respawn(self, fleet: Fleet, slot: int, rng: np.random.Generator, ego: Obstacle | None) -> None:
        """Replace the vehicle in `slot` by a new one at least respawn_ego_distance_m from the ego."""
        self.spawn(fleet, slot, rng, None if ego is None else ego.xy, self.params.respawn_ego_distance_m)
