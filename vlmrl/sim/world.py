"""SimWorld, the embedded vectorised simulator: an implementation of vlmrl.core.world.World.

SimWorld steps at 1/15 s: the ego follows a kinematic bicycle under (steer, throttle, brake); background
vehicles follow lanes with IDM and junction reservations (vlmrl.sim.traffic) and, with traffic_lights,
stop at red lights (vlmrl.sim.signals); every vehicle pair is tested for oriented-box overlap each step.
Frame = CARLA's (x east, y south, yaw from +x toward +y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vlmrl.core.geometry import wrap_angle
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import EGO_ID, CollisionEvent, EgoParams, SignalState, VehicleControl, WorldSnapshot
from vlmrl.sim.dynamics import EgoState, step_bicycle
from vlmrl.sim.idm import IdmParams
from vlmrl.sim.lanes import ConnectorIndex, DrivableMask, LaneLocator, LaneTable
from vlmrl.sim.signals import STAGE_S, SignalCycle
from vlmrl.sim.traffic import Obstacle, Traffic, TrafficParams
from vlmrl.sim.traffic.stoplines import StopLines
from vlmrl.sim.walkers import Walkers, WalkNetwork

if TYPE_CHECKING:
    from vlmrl.maps import LaneGraph

DT = 1.0 / 15.0
CLEAR_RADIUS_M = 10.0  # background vehicles this close to a (re)spawned ego are moved elsewhere


@dataclass
class _Stats:
    background_collisions: int = 0
    max_stopped_s: float = 0.0
    steps: int = 0
    respawns: int = 0
    stuck_removals: int = 0
    deadlocks_resolved: int = 0
    ego_collisions: int = 0
    red_light_runs: int = 0
    walker_hits: int = 0


class SimWorld:
    """The embedded simulator on a LaneGraph. Background traffic is set with set_traffic(n).

    reset(seed) re-seeds and respawns the current number of background vehicles; set_traffic(n) replaces
    them by n new ones. Controls outside their ranges are clipped; a NaN control raises ValueError.
    traffic_lights=False: every light is GREEN and nothing stops for one; True: the lights cycle (seeded
    offsets per junction) and background vehicles obey them (a no-op on a map without lights).
    set_pedestrians(n) puts n walkers on the sidewalks (vlmrl.sim.walkers); background vehicles yield to
    them on crossings, and the ego touching one is a PEDESTRIAN collision.
    """

    def __init__(
        self,
        graph: LaneGraph,
        *,
        seed: int | None = 0,
        steer_smoothing: float = 0.75,
        off_road_margin_m: float = 1.0,
        ego_params: EgoParams | None = None,
        traffic_params: TrafficParams | None = None,
        idm_params: IdmParams | None = None,
        traffic_lights: bool = False,
    ) -> None:
        if not 0.0 <= steer_smoothing < 1.0:
            raise ValueError(f"steer_smoothing must be in [0, 1), got {steer_smoothing}")
        self.graph = graph
        self.dt = DT
        self.steer_smoothing = steer_smoothing
        self.ego_params = ego_params or EgoParams()
        self.table = LaneTable(graph)
        self.drivable = DrivableMask(graph, self.table, off_road_margin_m)
        self.connectors = ConnectorIndex(self.table)
        self.locator = LaneLocator(self.table)
        self.lights = SignalCycle(graph) if traffic_lights and len(graph.signals) else None
        self.traffic = Traffic(
            self.table,
            graph.spawn_lane,
            graph.spawn_s,
            traffic_params or TrafficParams(),
            idm_params or IdmParams(),
            None if self.lights is None else StopLines(graph.n_lanes, graph.signal_lanes),
        )
        self.ego_extent = np.array([self.ego_params.half_length_m, self.ego_params.half_width_m])
        self.signal_states = np.full(len(graph.signals), int(SignalState.GREEN), dtype=np.int64)
        self.n_vehicles = 0
        self.n_walkers = 0
        self.walkers: Walkers | None = None  # built on the first set_pedestrians(n > 0)
        self._walker_contacts: set[tuple[int, int]] = set()
        self.reset(seed)

    # ------------------------------------------------------------------------------------- protocol

    def reset(self, seed: int | None) -> None:
        """Re-seed, remove the ego, respawn the background vehicles and zero the clock and stats."""
        # Two streams: the vehicles reset() respawns draw from their own, so what follows (set_traffic,
        # steps) depends only on the seed, not on how many vehicles the previous episode had.
        # The walkers' streams come third, so the vehicles' are the same with or without walkers.
        main, respawn, walking = np.random.SeedSequence(seed).spawn(3)
        walker_main, walker_respawn = walking.spawn(2)
        self.rng = np.random.default_rng(main)
        self.walker_rng = np.random.default_rng(walker_main)
        self.time_s = 0.0
        self.frame = 0
        self.ego: EgoState | None = None
        self.applied = VehicleControl()
        self._stats = _Stats()
        if self.lights is not None:
            self.lights.reset(seed)
            self.signal_states = self.lights.states(self.time_s)
        self.traffic.populate(self.n_vehicles, np.random.default_rng(respawn), None)
        self._walker_contacts = set()
        if self.walkers is not None:
            self.walkers.populate(self.n_walkers, np.random.default_rng(walker_respawn))

    def spawn_ego(self, x: float, y: float, yaw_deg: float) -> WorldSnapshot:
        """Place (or teleport) the ego at rest with its box centre at (x, y); nearby traffic is moved away."""
        yaw = math.radians(yaw_deg)
        offset = self.ego_params.centre_offset_m
        self.ego = EgoState(x - offset * math.cos(yaw), y - offset * math.sin(yaw), yaw, 0.0)
        self.applied = VehicleControl()
        centre = np.array([x, y], dtype=np.float64)
        self.traffic.clear_around(centre, CLEAR_RADIUS_M, self.rng)
        return self._snapshot([], self._ego_off_road())

    def set_traffic(self, n_vehicles: int) -> None:
        """Replace the background traffic by n_vehicles new vehicles (0 empty, 20 regular, 40 dense)."""
        if n_vehicles < 0:
            raise ValueError(f"n_vehicles must be >= 0, got {n_vehicles}")
        self.n_vehicles = int(n_vehicles)
        ego_xy = None if self.ego is None else self._ego_centre()
        self.traffic.populate(self.n_vehicles, self.rng, ego_xy)

    def set_pedestrians(self, n_walkers: int) -> None:
        """Replace the walkers by n_walkers new ones at random places on the map's sidewalks (0: none)."""
        if n_walkers < 0:
            raise ValueError(f"n_walkers must be >= 0, got {n_walkers}")
        self.n_walkers = int(n_walkers)
        if self.walkers is not None or self.n_walkers:
            self._walkers().populate(self.n_walkers, self.walker_rng)
        self._walker_contacts = set()

    def step(self, control: VehicleControl | None) -> WorldSnapshot:
        """Advance one dt. `None` applies no control (traffic only when no ego has been spawned)."""
        obstacle = None
        if self.ego is not None:
            self._apply_control(control or VehicleControl())
            step_bicycle(
                self.ego,
                self.applied.steer,
                self.applied.throttle,
                self.applied.brake,
                self.ego_params,
                self.dt,
            )
            centre = self._ego_centre()
            x, y = float(centre[0]), float(centre[1])
            lane, s = self.locator.locate(x, y, self.ego.yaw_rad)
            connectors = self.connectors.lanes_at(x, y)
            obstacle = Obstacle(
                centre, self.ego.yaw_rad, self.ego_extent, self.ego.speed_ms, connectors, lane, s
            )
        self.time_s += self.dt
        self.frame += 1
        lights = None
        if self.lights is not None:
            self.signal_states = lights = self.lights.states(self.time_s)
        walkers = self.walkers if self.walkers is not None and self.walkers.n else None
        walker_gap = None if walkers is None else walkers.vehicle_gaps(self.traffic.fleet)
        events = self.traffic.step(self.dt, self.time_s, self.rng, obstacle, lights, walker_gap)
        stats = self._stats
        stats.steps += 1
        stats.background_collisions += len(events.crashes)
        stats.respawns += events.respawned
        stats.stuck_removals += events.stuck
        stats.deadlocks_resolved += events.deadlocks
        stats.red_light_runs += events.red_light_runs
        stats.max_stopped_s = max(stats.max_stopped_s, self.traffic.max_stopped_s)
        collisions = []
        if self.ego is not None:
            speed_kmh = self.ego.speed_ms * 3.6
            for slot in events.ego_contacts:
                other = int(self.traffic.fleet.ids[slot])
                collisions.append(CollisionEvent(EGO_ID, other, int(CollisionKind.VEHICLE), speed_kmh))
        if walkers is not None:
            collisions += self._step_walkers(walkers, obstacle)
        stats.ego_collisions += len(collisions)
        return self._snapshot(collisions, self._ego_off_road())

    def close(self) -> None:
        """Nothing to release: the world lives in this process."""

    # ------------------------------------------------------------------------------------ extras

    @property
    def stats(self) -> dict:
        """Background-traffic counters since reset (for benchmarks and sanity checks)."""
        s = self._stats
        return {
            "background_collisions": s.background_collisions,
            "max_stopped_s": s.max_stopped_s,
            "steps": s.steps,
            "respawns": s.respawns,
            "stuck_removals": s.stuck_removals,
            "deadlocks_resolved": s.deadlocks_resolved,
            "ego_collisions": s.ego_collisions,
            "red_light_runs": s.red_light_runs,
            "walker_hits": s.walker_hits,
        }

    def add_vehicle(
        self,
        route: list[int],
        s: float = 0.0,
        *,
        speed_ms: float = 0.0,
        desired_speed_ms: float | None = None,
    ) -> int:
        """Place one more background vehicle on a lane route (lane indices, each a successor of the last)
        at s metres along its first lane; returns its id. For scenarios and tests."""
        slot = self.traffic.add_slots(1)
        desired = self.traffic.params.speed_limit_ms if desired_speed_ms is None else desired_speed_ms
        return self.traffic.place(slot, list(route), s, speed_ms, desired, self.rng)

    def set_desired_speed(self, vehicle_id: int, speed_ms: float) -> None:
        """Change a background vehicle's desired speed (0 makes it brake to a stop)."""
        slot = np.flatnonzero(self.traffic.fleet.ids == vehicle_id)
        if slot.size == 0:
            raise KeyError(f"no background vehicle with id {vehicle_id}")
        self.traffic.fleet.desired[slot[0]] = speed_ms

    def add_walker(self, walkway: int, s: float = 0.0, *, forward: bool = True, speed_ms: float = 1.3) -> int:
        """Place one more walker on a walkway (an index into the graph's walk_* arrays) at s metres along
        it, walking towards its last point (forward) or its first; returns its id. Like add_vehicle, it
        is not counted in n_walkers (reset respawns those only). For scenarios and tests."""
        return self._walkers().place(walkway, s, forward, speed_ms)

    def add_crossing_walker(self, points: np.ndarray, *, speed_ms: float = 1.3, heedless: bool = True) -> int:
        """Put a walker at the start of a crossing of its own along the polyline `points` (K,2) m, laid
        anywhere (out from behind a parked car, say): it walks to the end and stands there. A `heedless`
        one steps out whatever comes (background vehicles still stop for it). Returns its id."""
        walkers = self._walkers()
        return walkers.place(walkers.net.add_crossing(points), 0.0, True, speed_ms, heedless=heedless)

    def set_light_green_at(self, signal: int, time_s: float) -> None:
        """Shift the cycle of the junction of light `signal` (an index into graph.signals) so that its
        group turns green at sim time time_s, the other groups keeping their turns (for scenarios that
        time a light, as ScenarioRunner sets the ego's green). Needs traffic_lights=True."""
        lights = self.lights
        if lights is None:
            raise ValueError("this world's lights do not cycle: build it with traffic_lights=True")
        junction = int(lights.junction[signal])
        turn_s = float(lights.turn[signal]) * STAGE_S
        lights.offset_s[junction] = (turn_s - time_s) % lights.cycle_s[junction]
        self.signal_states = lights.states(self.time_s)

    # ----------------------------------------------------------------------------------- internals

    def _walkers(self) -> Walkers:
        """The walkers, built on first use (the walkway network costs a little to prepare)."""
        if self.walkers is None:
            self.walkers = Walkers(WalkNetwork(self.graph, self.table))
        return self.walkers

    def _step_walkers(self, walkers: Walkers, ego: Obstacle | None) -> list[CollisionEvent]:
        """Move the walkers after the vehicles; count background vehicles newly touching one (walker_hits)
        and report the ego's contacts with walkers (kind PEDESTRIAN)."""
        fleet = self.traffic.fleet
        walkers.step(self.dt, fleet, ego, self.walker_rng)
        contacts = walkers.contacts(fleet, ego)
        touching = {(int(walkers.ids[w]), int(fleet.ids[v])) for w, v in contacts.vehicles}
        self._stats.walker_hits += len(touching - self._walker_contacts)
        self._walker_contacts = touching
        if ego is None:
            return []
        speed_kmh = ego.speed_ms * 3.6
        kind = int(CollisionKind.PEDESTRIAN)
        return [CollisionEvent(EGO_ID, int(walkers.ids[w]), kind, speed_kmh) for w in contacts.ego]

    def _apply_control(self, control: VehicleControl) -> None:
        self.applied = control.applied_after(self.applied, self.steer_smoothing)

    def _ego_centre(self) -> np.ndarray:
        ego, offset = self.ego, self.ego_params.centre_offset_m
        assert ego is not None  # callers check has_ego first
        return np.array(
            [ego.rear_x + offset * math.cos(ego.yaw_rad), ego.rear_y + offset * math.sin(ego.yaw_rad)]
        )

    def _ego_off_road(self) -> bool:
        if self.ego is None:
            return False
        centre = self._ego_centre()
        return not self.drivable.on_road(float(centre[0]), float(centre[1]))

    def _snapshot(self, collisions: list[CollisionEvent], off_road: bool) -> WorldSnapshot:
        t = self.traffic.fleet
        act = t.active
        if self.ego is not None:
            ego_xy = self._ego_centre()
            yaw, speed = self.ego.yaw_rad, self.ego.speed_ms
        else:
            ego_xy, yaw, speed = np.zeros(2), 0.0, 0.0
        snapshot = WorldSnapshot(
            time_s=self.time_s,
            frame=self.frame,
            ego_xy=ego_xy,
            ego_yaw_rad=yaw,
            ego_speed_ms=speed,
            ego_velocity=np.array([speed * math.cos(yaw), speed * math.sin(yaw)]),
            ego_control=VehicleControl(self.applied.steer, self.applied.throttle, self.applied.brake),
            ego_extent=self.ego_extent.copy(),
            actor_ids=t.ids[act],
            actor_xy=t.xy[act],
            actor_yaw_rad=wrap_angle(t.yaw[act]),
            actor_speed_ms=t.speed[act],
            actor_extent=t.extent[act],
            collisions=collisions,
            off_road=off_road,
            signals=self.signal_states.copy(),
            has_ego=self.ego is not None,
        )
        walkers = self.walkers
        if walkers is not None and walkers.n:
            snapshot.walker_ids = walkers.ids.copy()
            snapshot.walker_xy = walkers.xy.copy()
            snapshot.walker_yaw_rad = wrap_angle(walkers.yaw)
            snapshot.walker_speed_ms = walkers.speed.copy()
            snapshot.walker_extent = walkers.extent.copy()
        return snapshot
