"""Traffic, the orchestrator: owns the fleet and runs one step as a sequence of named stages."""

from __future__ import annotations

import numpy as np

from vlmrl.sim.idm import IdmParams, idm_accel
from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.contacts import contact_candidates, detect_collisions
from vlmrl.sim.traffic.fleet import Fleet, Roster
from vlmrl.sim.traffic.interface import Obstacle, TrafficEvents, TrafficParams
from vlmrl.sim.traffic.junctions import junction_control, release_passed, yield_to_lights
from vlmrl.sim.traffic.leaders import Leaders, geometric_ego_leader, needs_geometric_search, path_leaders
from vlmrl.sim.traffic.paths import advance, curve_speed
from vlmrl.sim.traffic.spawning import Spawner
from vlmrl.sim.traffic.stoplines import WAIT_RANGE_M, StopLines, red_light_runs
from vlmrl.sim.traffic.upkeep import Removals, count_stopped_time, maintain

GRANT_EVERY_STEPS = 3  # junction grants are decided at 5 Hz
MAINTENANCE_EVERY_STEPS = 15  # stuck / crashed / deadlocked vehicles are handled once a second
LEADER_BUFFER_M = 0.05  # a vehicle never moves closer than this to its leader's bumper in one step
NO_REMOVALS = Removals()


class Traffic:
    """The background vehicles of one world: a Fleet of slot arrays, stepped together.

    Resizing (populate, add_slots) restarts the grant and maintenance clocks and max_stopped_s. With
    `stop_lines`, vehicles obey the light states each step is given.
    """

    def __init__(
        self,
        table: LaneTable,
        spawn_lane: np.ndarray,
        spawn_s: np.ndarray,
        params: TrafficParams,
        idm: IdmParams,
        stop_lines: StopLines | None = None,
    ) -> None:
        self.table = table
        self.stop_lines = stop_lines
        self.params = params
        self.idm = idm
        self.spawner = Spawner(table, spawn_lane, spawn_s, params)
        self._resize(Fleet.empty(0))

    def _resize(self, fleet: Fleet) -> None:
        """Adopt a fleet of a new size, with buffers to match."""
        self.fleet = fleet
        self.roster = Roster(fleet.n)
        self.max_stopped_s = 0.0  # longest current standstill of any vehicle, s
        self._tick = 0

    # ------------------------------------------------------------------------------------- vehicles

    def populate(self, n: int, rng: np.random.Generator, ego_xy: np.ndarray | None) -> None:
        """Replace all vehicles by n new ones at random spawn points (slots without room stay empty)."""
        self._resize(Fleet.empty(n))
        for slot in range(n):
            self.spawner.spawn(self.fleet, slot, rng, ego_xy, self.params.spawn_ego_distance_m)

    def add_slots(self, k: int) -> int:
        """Append k empty slots (keeping every vehicle); returns the first new slot."""
        first = self.fleet.n
        self._resize(self.fleet.grown(k))
        return first

    def place(
        self,
        slot: int,
        route: list[int],
        s: float,
        speed_ms: float,
        desired_ms: float,
        rng: np.random.Generator,
    ) -> int:
        """Put a vehicle in `slot` on the given lane route (then extended at random) at s on its first lane;
        returns its id."""
        return self.spawner.place(self.fleet, slot, route, s, speed_ms, desired_ms, rng)

    def clear_around(self, xy: np.ndarray, radius: float, rng: np.random.Generator) -> None:
        """Respawn every vehicle within radius of xy elsewhere (used when the ego is teleported there)."""
        fleet = self.fleet
        close = fleet.active & (((fleet.xy - xy) ** 2).sum(-1) < radius * radius)
        for slot in close.nonzero()[0]:
            self.spawner.spawn(fleet, slot, rng, xy, self.params.respawn_ego_distance_m)

    # ----------------------------------------------------------------------------------------- step

    def step(
        self,
        dt: float,
        time_s: float,
        rng: np.random.Generator,
        ego: Obstacle | None,
        signal_states: np.ndarray | None = None,
        walker_gap: np.ndarray | None = None,
    ) -> TrafficEvents:
        """Advance all vehicles by dt; returns this step's events. `signal_states` (S,) SignalState
        are the lights' states now (with stop_lines; None: no lights); `walker_gap` (N,) m is each
        vehicle's gap to the walkers it must stop for (None: none), a stop line like a junction's.

        1. leaders: in lane coordinates, then the ego by geometry where lanes cannot place it;
        2. contact candidates, from the positions before the move;
        3. traffic lights' stop lines (grants beyond a line to stop at given back), then junction stop
           lines (grants decided every GRANT_EVERY_STEPS steps);
        4. IDM and the move (curve speeds ahead; never past the leader's bumper; crashed ones stand);
        5. vehicles past their lane's end pass onto the next one (respawned at a dead end); new poses;
        6. crossings left behind are released;
        7. collisions on the moved boxes;
        8. stopped time (not while waiting for a light), before any removal;
        9. every MAINTENANCE_EVERY_STEPS steps, upkeep: removals, stale grants, empty slots refilled.
        """
        self._tick += 1
        fleet = self.fleet
        leaders = self._find_leaders(ego)
        pairs = contact_candidates(fleet, self.roster, ego)
        grant = self._tick % GRANT_EVERY_STEPS == 0
        stops, waiting = None, None
        if self.stop_lines is not None and signal_states is not None:
            stops = self.stop_lines.find(fleet, signal_states, self.idm)
            yield_to_lights(fleet, self.table, stops)
            waiting = stops.stop & (stops.line_m < WAIT_RANGE_M)
        line_gap = junction_control(
            fleet, self.table, leaders, self.params, self.idm, time_s, ego, grant, stops
        )
        if walker_gap is not None:
            line_gap = np.minimum(line_gap, walker_gap)
        moved = self._move(dt, leaders, line_gap)
        runs = 0 if stops is None else red_light_runs(stops, moved)
        respawned = self._pass_lane_ends(rng, ego)
        self._update_poses()
        release_passed(fleet)
        crashes, ego_contacts = detect_collisions(fleet, pairs, ego, time_s, self.params.crash_freeze_s)
        self.max_stopped_s = count_stopped_time(fleet, dt, waiting)
        removals = NO_REMOVALS
        if self._tick % MAINTENANCE_EVERY_STEPS == 0:
            elapsed_s = dt * MAINTENANCE_EVERY_STEPS
            removals = maintain(
                fleet, self.table, self.spawner, leaders, self.params, time_s, elapsed_s, rng, ego
            )
        return TrafficEvents(
            crashes=tuple(crashes),
            ego_contacts=tuple(ego_contacts),
            respawned=respawned + removals.respawned,
            stuck=removals.stuck,
            deadlocks=removals.deadlocks,
            red_light_runs=runs,
        )

    def _find_leaders(self, ego: Obstacle | None) -> Leaders:
        """Each vehicle's leader: on its path in lane coordinates, or the ego found by geometry."""
        if ego is not None:
            self.roster.load(self.fleet, ego)
        leaders = path_leaders(self.fleet, self.table, self.roster, ego)
        if ego is not None and needs_geometric_search(ego):
            geometric_ego_leader(self.fleet, self.table, leaders, ego, self.params.lateral_margin_m)
        return leaders

    def _move(self, dt: float, leaders: Leaders, line_gap: np.ndarray) -> np.ndarray:
        """IDM towards the nearer of leader and stop line, at most the desired and curve speeds; speeds stay
        >= 0 and nobody moves past its leader's bumper; empty slots and crashed vehicles stand still.
        Returns each vehicle's move (N,) m."""
        fleet = self.fleet
        gap = np.minimum(leaders.gap, line_gap)
        lead_speed = np.where(line_gap < leaders.gap, 0.0, leaders.speed)
        desired = np.minimum(fleet.desired, curve_speed(fleet, self.table))
        accel = idm_accel(fleet.speed, desired, gap, fleet.speed - lead_speed, self.idm)
        speed = np.maximum(fleet.speed + accel * dt, 0.0)
        move = np.minimum(speed * dt, np.maximum(gap - LEADER_BUFFER_M, 0.0))
        move[~fleet.active | (fleet.crashed_until < np.inf)] = 0.0
        fleet.speed = move * (1.0 / dt)
        fleet.s += move
        return move

    def _pass_lane_ends(self, rng: np.random.Generator, ego: Obstacle | None) -> int:
        """Put vehicles past their lane's end onto the next lane (respawned at a dead end); returns the
        number respawned."""
        fleet, length = self.fleet, self.table.length
        respawned = 0
        passed = fleet.active & (fleet.s >= length[fleet.path[:, 0]])
        for slot in passed.nonzero()[0]:
            while fleet.active[slot] and fleet.s[slot] >= length[fleet.path[slot, 0]]:
                if not advance(fleet, self.table, slot, rng):
                    self.spawner.respawn(fleet, slot, rng, ego)
                    respawned += 1
        return respawned

    def _update_poses(self) -> None:
        """Centre and heading of every vehicle from its (lane, s); empty slots stay parked."""
        fleet = self.fleet
        xy, fleet.yaw = self.table.pose(fleet.path[:, 0], fleet.s)
        fleet.xy = np.where(fleet.active[:, None], xy, fleet.xy)
