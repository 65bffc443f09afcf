"""Background traffic: vehicles that follow random lane routes with IDM and yield at junctions.

All vehicle state lives in arrays indexed by slot. A vehicle is a position s along the first lane of
its path (a short FIFO of lanes, extended at random along the lane graph as it is consumed). Each step:

1. leaders in lane coordinates: vehicles (and the ego when it drives along a lane) sorted by
   (lane, s) and one searchsorted give each vehicle the nearest one ahead on its path, through
   junctions; a vehicle on a diverging connector also counts on its siblings' lanes while they
   overlap. Where lanes cannot place the ego (off a lane, inside a junction), points sampled along
   each path are tested against the ego's box instead;
2. junction reservation: a vehicle approaching a junction asks for the connector lanes it will drive;
   it is granted them first come, first served, unless a vehicle holding a conflicting connector (or the
   ego on one) is inside; a vehicle without a grant stops at the junction entry; a grant is held until the
   vehicle's rear leaves the junction, so a vehicle inside is never stopped by a later arrival;
3. IDM gives the acceleration (desired speed lowered ahead of curves); speeds never go negative and a
   vehicle never moves past its leader's bumper;
4. boxes are tested for overlap (crashed vehicles freeze, then leave); stuck vehicles and cycles of
   vehicles blocking each other (deadlocks) are removed and respawned away from the ego; stopped time
   is accumulated before any respawn so that gridlock stays visible in the statistics.

Python loops run only over events (a vehicle passing onto its next lane, a spawn, a grant request).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vlmrl.sim.collisions import boxes_overlap
from vlmrl.sim.idm import IdmParams, idm_accel
from vlmrl.sim.lanes import LaneTable

# Half extents (length, width) of CARLA's Tesla Model 3, Audi TT and Chevrolet Impala: the reference's fleet.
FLEET_EXTENTS = np.array([[2.396, 1.082], [2.090, 0.997], [2.680, 1.010]])
PATH_LANES = 12  # lanes kept ahead in each vehicle's path
GROUP_LANES = 4  # lanes of one junction crossing (connectors chained through short gaps)
GROUP_GAP_M = 8.0  # connectors separated by a shorter ordinary lane are reserved as one crossing
SAMPLE_STEP_M = 2.0  # below the smallest inflated box length (about 4.6 m), so no box is stepped over
N_SAMPLES = 15
CONTACT_SLACK_M = 3.0  # pairs this much beyond touching before a step cannot touch after it
DEADLOCK_GAP_M = 8.0  # only a leader this close blocks (a leader found around a loop does not)
EXIT_MOVING_MS = 1.0  # a vehicle beyond the junction this fast will make room
GRANT_EVERY_STEPS = 3  # junction grants are decided at 5 Hz
MAINTENANCE_EVERY_STEPS = 15  # stuck / crashed / deadlocked vehicles are handled once a second
LANE_KEY_SPAN_M = 1e5  # sort key = lane * span + s (every lane is shorter than the span)
LEADER_COLUMNS = 6  # path lanes searched for a leader (Town02's shortest lane is 11 m: >= 55 m ahead)
ADVISORY_DECEL_MS2 = 2.0  # deceleration assumed when slowing down for a curve ahead
LOOKAHEAD_M = SAMPLE_STEP_M * (N_SAMPLES - 1)
HEAD_DISTANCE_M = 6.0  # a queue head this close to its junction claims its turn
ROW_SPAN_M = 1e7  # per-row offset that makes one searchsorted serve all paths
STOPPED_MS = 0.1
# Per-vehicle state arrays (first axis = slot), kept when slots are added.
SLOT_ARRAYS = (
    "active",
    "ids",
    "path",
    "path_end",
    "path_count",
    "s",
    "speed",
    "desired",
    "extent",
    "xy",
    "yaw",
    "stopped_s",
    "crashed_until",
    "arrival",
    "next_group",
    "next_start",
    "next_end",
    "held",
    "held_start",
    "held_end",
    "granted_at",
    "path_start",
)
PARKED_XY = 1e7  # where empty slots sit, far from everything


@dataclass(frozen=True)
class TrafficParams:
    """Behaviour of the background vehicles."""

    speed_limit_ms: float = 30.0 / 3.6  # the towns' urban limit
    desired_speed_range: tuple[float, float] = (0.75, 1.0)  # per-vehicle fraction of the limit
    lateral_margin_m: float = 0.3  # clearance added to both half widths when looking for obstacles
    approach_margin_m: float = 10.0  # a junction is requested this far beyond the braking distance
    grant_patience_s: float = 5.0  # a granted vehicle stopped this long before the junction gives it up
    deadlock_s: float = 3.0  # vehicles stopped in a cycle of leaders this long: one is removed
    stuck_timeout_s: float = 30.0  # a vehicle stopped this long is removed
    crash_freeze_s: float = 1.0  # crashed vehicles stay (stopped) this long, then are removed
    spawn_clearance_m: float = 20.0  # no other vehicle this close to a spawn point
    respawn_ego_distance_m: float = 40.0  # respawns happen at least this far from the ego
    spawn_ego_distance_m: float = 10.0  # initial spawns keep this far from the ego


@dataclass
class Obstacle:
    """The ego as seen by traffic: a box, a speed and the connector lanes it stands on."""

    xy: np.ndarray  # (2,)
    yaw_rad: float
    extent: np.ndarray  # (2,)
    speed_ms: float
    connectors: np.ndarray  # int64 connector lanes it stands on
    lane: int = -1  # the lane it drives along (heading agrees, close to the centre), -1 if none
    s: float = 0.0  # its distance along that lane


class Traffic:
    """The background vehicles of one world: arrays per slot, stepped together."""

    def __init__(
        self,
        table: LaneTable,
        spawn_lane: np.ndarray,
        spawn_s: np.ndarray,
        params: TrafficParams,
        idm: IdmParams,
    ) -> None:
        self.table = table
        self.params = params
        self.idm = idm
        usable = table.live[spawn_lane]
        if not usable.any():
            usable = np.ones(len(spawn_lane), dtype=bool)
        self.spawn_lane = np.asarray(spawn_lane, dtype=np.int64)[usable]
        self.spawn_s = np.asarray(spawn_s, dtype=np.float64)[usable]
        self.spawn_xy, _ = table.pose(self.spawn_lane, self.spawn_s)
        self.sample_d = np.arange(N_SAMPLES) * SAMPLE_STEP_M
        self.next_id = 1
        self.allocate(0)

    def allocate(self, n: int) -> None:
        """Empty all slots and make room for n vehicles."""
        self.n = n
        self.active = np.zeros(n, dtype=bool)
        self.ids = np.full(n, -1, dtype=np.int64)
        self.path = np.zeros((n, PATH_LANES), dtype=np.int64)
        self.path_end = np.full((n, PATH_LANES), np.inf)
        self.path_start = np.full((n, PATH_LANES), np.inf)
        self.path_count = np.zeros(n, dtype=np.int64)
        self.s = np.zeros(n)
        self.speed = np.zeros(n)
        self.desired = np.ones(n)
        self.extent = np.tile(FLEET_EXTENTS[0], (n, 1))
        self.xy = np.full((n, 2), PARKED_XY)
        self.yaw = np.zeros(n)
        self.stopped_s = np.zeros(n)
        self.crashed_until = np.full(n, np.inf)
        self.arrival = np.full(n, np.inf)
        self.next_group = np.full((n, GROUP_LANES), -1, dtype=np.int64)
        self.next_start = np.full(n, np.inf)
        self.next_end = np.full(n, np.inf)
        self.held = np.full((n, 2, GROUP_LANES), -1, dtype=np.int64)  # up to two crossings held at once
        self.held_start = np.full((n, 2), -np.inf)
        self.held_end = np.full((n, 2), -np.inf)
        self.granted_at = np.full(n, np.inf)
        self.leader = np.full(n, -1, dtype=np.int64)
        self.gap = np.full(n, np.inf)
        self.lead_speed = np.zeros(n)
        self.max_stopped_s = 0.0
        self._tick = 0
        self._upper = np.triu(np.ones((n, n + 1), dtype=bool), k=1)  # pairs (i, j > i), column n = the ego
        self._contact_pairs = (np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64))
        self._rows = np.arange(n)[:, None]
        # Fleet buffers: the vehicles plus the ego as entry n, refilled every step the ego exists.
        self._lane = np.zeros(n + 1, dtype=np.int64)
        self._s = np.zeros(n + 1)
        self._half = np.zeros(n + 1)
        self._speed = np.zeros(n + 1)
        self._valid = np.zeros(n + 1, dtype=bool)
        self._xy = np.zeros((n + 1, 2))
        self._radius_all = np.zeros(n + 1)

    def add_slots(self, k: int) -> int:
        """Append k empty slots (keeping every vehicle); returns the first new slot."""
        first = self.n
        old = {name: getattr(self, name) for name in SLOT_ARRAYS}
        self.allocate(first + k)
        for name, value in old.items():
            getattr(self, name)[:first] = value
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
        """Put a vehicle in `slot` on the given lane route (then extended at random) at s on its first lane."""
        self.remove(slot)
        self.ids[slot] = self.next_id
        self.next_id += 1
        self.active[slot] = True
        route = route[:PATH_LANES]
        self.path[slot] = route[-1]
        self.path[slot, : len(route)] = route
        self.path_end[slot] = np.inf
        self.path_end[slot, : len(route)] = np.cumsum(self.table.length[route])
        self.path_count[slot] = len(route)
        self._extend(slot, rng)
        self.s[slot] = s
        self.speed[slot] = speed_ms
        self.desired[slot] = desired_ms
        self.xy[slot], self.yaw[slot] = self.table.pose(np.array(route[0]), np.array(s))
        self._refresh_next_group(slot)
        return int(self.ids[slot])

    # ----------------------------------------------------------------------------------------- spawning

    def populate(self, n: int, rng: np.random.Generator, ego_xy: np.ndarray | None) -> None:
        """Replace all vehicles by n new ones at random spawn points (slots without room stay empty)."""
        self.allocate(n)
        for slot in range(n):
            self.spawn(slot, rng, ego_xy, self.params.spawn_ego_distance_m)

    def spawn(
        self, slot: int, rng: np.random.Generator, ego_xy: np.ndarray | None, ego_distance: float
    ) -> bool:
        """Put a new vehicle in `slot` at a random free spawn point (the slot stays empty if none is free)."""
        self.remove(slot)
        others = self.xy[self.active]
        for clearance, ego_dist in (
            (self.params.spawn_clearance_m, ego_distance),
            (10.0, min(ego_distance, 20.0)),
        ):
            free = np.ones(len(self.spawn_xy), dtype=bool)
            if len(others):
                d2 = ((self.spawn_xy[:, None, :] - others[None, :, :]) ** 2).sum(-1)
                free &= d2.min(axis=1) > clearance * clearance
            if ego_xy is not None:
                free &= ((self.spawn_xy - ego_xy) ** 2).sum(-1) > ego_dist * ego_dist
            if free.any():
                break
        else:
            return False
        choice = int(rng.choice(np.flatnonzero(free)))
        low, high = self.params.desired_speed_range
        desired = self.params.speed_limit_ms * rng.uniform(low, high)
        self.place(slot, [int(self.spawn_lane[choice])], float(self.spawn_s[choice]), 0.0, desired, rng)
        self.extent[slot] = FLEET_EXTENTS[rng.integers(len(FLEET_EXTENTS))]
        return True

    def remove(self, slot: int) -> None:
        """Empty a slot (its vehicle leaves the world)."""
        self.active[slot] = False
        self.ids[slot] = -1
        self.xy[slot] = PARKED_XY + 10.0 * slot
        self.speed[slot] = 0.0
        self.stopped_s[slot] = 0.0
        self.crashed_until[slot] = np.inf
        self.arrival[slot] = np.inf
        self.held[slot] = -1
        self.held_start[slot] = -np.inf
        self.held_end[slot] = -np.inf
        self.next_group[slot] = -1
        self.next_start[slot] = np.inf
        self.next_end[slot] = np.inf

    # ------------------------------------------------------------------------------------------ paths

    def _extend(self, slot: int, rng: np.random.Generator) -> None:
        """Fill the path FIFO with random successors; past a dead end the last lane repeats (end = inf)."""
        count = self.path_count[slot]
        while count < PATH_LANES:
            options = self.table.live_successors[self.path[slot, count - 1]]
            if not options:
                self.path[slot, count:] = self.path[slot, count - 1]
                break
            lane = options[int(rng.integers(len(options)))] if len(options) > 1 else options[0]
            self.path[slot, count] = lane
            self.path_end[slot, count] = self.path_end[slot, count - 1] + self.table.length[lane]
            count += 1
        self.path_count[slot] = count
        self.path_start[slot] = self.path_end[slot] - self.table.length[self.path[slot]]

    def _advance(self, slot: int, rng: np.random.Generator) -> bool:
        """Move a vehicle whose centre passed its lane's end onto the next lane; False at a dead end."""
        if self.path_count[slot] < 2:
            return False
        shift = self.table.length[self.path[slot, 0]]
        self.path[slot, :-1] = self.path[slot, 1:]
        self.path_end[slot, :-1] = self.path_end[slot, 1:] - shift
        self.path_end[slot, -1] = np.inf
        self.path_count[slot] -= 1
        self.s[slot] -= shift
        self.next_start[slot] -= shift
        self.next_end[slot] -= shift
        self.held_start[slot] -= shift
        self.held_end[slot] -= shift
        self._extend(slot, rng)
        if self.next_group[slot, 0] < 0:
            self._refresh_next_group(slot)
        return True

    def _refresh_next_group(self, slot: int) -> None:
        """Find the next junction crossing on the path that the vehicle does not hold yet."""
        self.next_group[slot] = -1
        self.next_start[slot] = np.inf
        self.next_end[slot] = np.inf
        path, ends = self.path[slot], self.path_end[slot]
        count = int(self.path_count[slot])
        connector = self.table.is_connector
        held = set(self.held[slot].ravel().tolist())
        k = 1
        while k < count and (not connector[path[k]] or int(path[k]) in held):
            k += 1
        if k >= count:
            return
        group = [int(path[k])]
        last = k
        j = k + 1
        while j < count and len(group) < GROUP_LANES:
            if connector[path[j]]:
                group.append(int(path[j]))
                last = j
            elif not (self.table.length[path[j]] < GROUP_GAP_M and j + 1 < count and connector[path[j + 1]]):
                break
            j += 1
        self.next_group[slot, : len(group)] = group
        self.next_start[slot] = ends[k] - self.table.length[path[k]]
        self.next_end[slot] = ends[last]

    # ------------------------------------------------------------------------------------------- step

    def step(self, dt: float, time_s: float, rng: np.random.Generator, ego: Obstacle | None) -> dict:
        """Advance all vehicles by dt; returns this step's events (crash pairs, ego contacts, respawns)."""
        self._tick += 1
        act = self.active
        if ego is not None:
            self._load_fleet(ego)
        self._path_leaders(ego)
        if ego is not None and (ego.lane < 0 or ego.connectors.size):
            self._geometric_leaders(ego)
        self._contact_candidates(ego)
        line_gap = self._junction_control(time_s, ego, grant=self._tick % GRANT_EVERY_STEPS == 0)
        gap = np.minimum(self.gap, line_gap)
        lead_speed = np.where(line_gap < self.gap, 0.0, self.lead_speed)
        desired = np.minimum(self.desired, self._curve_speed())
        accel = idm_accel(self.speed, desired, gap, self.speed - lead_speed, self.idm)
        speed = np.maximum(self.speed + accel * dt, 0.0)
        move = np.minimum(speed * dt, np.maximum(gap - 0.05, 0.0))
        move[~act | (self.crashed_until < np.inf)] = 0.0
        self.speed = move * (1.0 / dt)
        self.s += move
        events = {"crashes": [], "ego_contacts": [], "respawned": 0, "stuck": 0, "deadlocks": 0}
        passed = np.flatnonzero(act & (self.s >= self.table.length[self.path[:, 0]]))
        for slot in passed:
            while self.active[slot] and self.s[slot] >= self.table.length[self.path[slot, 0]]:
                if not self._advance(slot, rng):
                    self._respawn(slot, rng, ego, events)
        xy, self.yaw = self.table.pose(self.path[:, 0], self.s)
        self.xy = np.where(self.active[:, None], xy, self.xy)
        self._release_grants()
        self._detect_collisions(time_s, ego, events)
        self.stopped_s = np.where(self.speed < STOPPED_MS, self.stopped_s + dt, 0.0)
        self.stopped_s[~self.active] = 0.0
        self.max_stopped_s = float(self.stopped_s.max(initial=0.0))
        if self._tick % MAINTENANCE_EVERY_STEPS == 0:
            self._maintain(time_s, dt * MAINTENANCE_EVERY_STEPS, rng, ego, events)
        return events

    def _path_leaders(self, ego: Obstacle | None) -> None:
        """Leaders found in lane coordinates: the nearest vehicle ahead on the lanes of each path.

        Vehicles (and the ego, when it drives along a lane) are sorted by (lane, s); one searchsorted
        finds, for every path lane of every vehicle, the first vehicle on it (on its own lane: the first
        one ahead of it). A vehicle on a lane that starts where a path lane starts (a diverging
        connector) also counts on that path lane while it is still within their common first stretch.
        """
        n, table = self.n, self.table
        self.gap = np.full(n, np.inf)
        self.leader = np.full(n, -1, dtype=np.int64)
        self.lead_speed = np.zeros(n)
        if ego is None:
            lane0, s, half_length, speed = self.path[:, 0], self.s, self.extent[:, 0], self.speed
            active = self.active
        else:  # the ego is entry n of the fleet buffers (filled by _load_fleet)
            lane0, s, half_length, speed, active = self._lane, self._s, self._half, self._speed, self._valid
        sib = table.siblings[lane0]
        shared = (
            (sib >= 0) & (s[:, None] - half_length[:, None] < table.sibling_overlap[lane0]) & active[:, None]
        )
        owner = np.concatenate([np.flatnonzero(active), np.nonzero(shared)[0]])
        if owner.size < 2:
            return
        keys = np.concatenate([lane0[active], sib[shared]]) * LANE_KEY_SPAN_M + s[owner]
        order = np.argsort(keys)
        keys, owner = keys[order], owner[order]
        lanes = self.path[:, :LEADER_COLUMNS]
        floor = np.full((n, LEADER_COLUMNS), -1.0)
        floor[:, 0] = self.s
        low = lanes * LANE_KEY_SPAN_M
        found = np.minimum(np.searchsorted(keys, (low + floor).ravel(), side="right"), len(keys) - 1)
        found = found.reshape(n, LEADER_COLUMNS)
        hit_keys = keys[found]
        on_lane = (hit_keys < low + LANE_KEY_SPAN_M) & (hit_keys > low + floor) & (owner[found] != self._rows)
        column = np.argmax(on_lane, axis=1)
        rows = np.flatnonzero(on_lane[self._rows[:, 0], column] & self.active)
        if rows.size == 0:
            return
        column = column[rows]
        entry = found[rows, column]
        leader = owner[entry]
        along = self.path_start[rows, column] + (keys[entry] - low[rows, column]) - self.s[rows]
        self.gap[rows] = np.maximum(along - self.extent[rows, 0] - half_length[leader], 0.0)
        self.leader[rows] = leader
        self.lead_speed[rows] = speed[leader]

    def _contact_candidates(self, ego: Obstacle | None) -> None:
        """Pairs (i, j > i; j = n is the ego) close enough before the step to touch after it."""
        if ego is None:
            xy, radius, valid = self.xy, self._radius(), self.active
        else:
            xy, radius = self._xy, self._radius_all
            valid = self._valid.copy()
            valid[self.n] = True
        dx = xy[None, :, 0] - self.xy[:, None, 0]
        dy = xy[None, :, 1] - self.xy[:, None, 1]
        touch = radius[: self.n, None] + radius[None, :] + CONTACT_SLACK_M
        close = (dx * dx + dy * dy < touch * touch) & self._upper[:, : len(xy)] & valid[None, :]
        close &= self.active[:, None]
        self._contact_pairs = np.nonzero(close)

    def _load_fleet(self, ego: Obstacle) -> None:
        """Copy the vehicles and the ego (entry n) into the fleet buffers (cheaper than appending)."""
        n = self.n
        self._lane[:n] = self.path[:, 0]
        self._lane[n] = max(ego.lane, 0)
        self._s[:n] = self.s
        self._s[n] = ego.s
        self._half[:n] = self.extent[:, 0]
        self._half[n] = ego.extent[0]
        self._speed[:n] = self.speed
        self._speed[n] = ego.speed_ms
        self._valid[:n] = self.active
        self._valid[n] = ego.lane >= 0  # in the lane search only while it drives along a lane
        self._xy[:n] = self.xy
        self._xy[n] = ego.xy
        self._radius_all[:n] = self._radius()
        self._radius_all[n] = math.hypot(ego.extent[0], ego.extent[1])

    def _radius(self) -> np.ndarray:
        return np.hypot(self.extent[:, 0], self.extent[:, 1])

    def _curve_speed(self) -> np.ndarray:
        """Speed from which each vehicle can still slow down comfortably for the curves of its next lanes."""
        table = self.table
        idx, _ = table.locate(self.path[:, 0], self.s)
        limit = table.advisory[idx]
        for k in (1, 2):
            room = np.maximum(self.path_start[:, k] - self.s, 0.0)
            entry = table.advisory[table.offset[self.path[:, k]]]
            limit = np.minimum(limit, np.sqrt(entry * entry + 2.0 * ADVISORY_DECEL_MS2 * room))
        return limit

    def _sample_paths(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line points and headings every SAMPLE_STEP_M ahead on the paths of `rows` (R,K)."""
        r = len(rows)
        dist = self.s[rows, None] + self.sample_d[None, :]
        # One searchsorted over all rows at once: rows are made disjoint by a large per-row offset.
        row_offset = np.arange(r)[:, None] * ROW_SPAN_M
        ends = np.minimum(self.path_end[rows], ROW_SPAN_M * 0.5) + row_offset
        flat = np.searchsorted(ends.ravel(), (dist + row_offset).ravel(), side="right").reshape(r, N_SAMPLES)
        k = np.minimum(flat - np.arange(r)[:, None] * PATH_LANES, PATH_LANES - 1)
        lane = np.take_along_axis(self.path[rows], k, axis=1)
        start = np.take_along_axis(self.path_start[rows], k, axis=1)
        if not np.isfinite(start).all():  # past a dead end: measure from the last real lane's start
            last = self.path_start[rows, self.path_count[rows] - 1][:, None]
            start = np.where(np.isfinite(start), start, last)
        idx, frac = self.table.locate(lane, dist - start)
        return self.table.xy[idx] + self.table.dxy[idx] * frac[..., None], self.table.yaw[idx]

    def _geometric_leaders(self, ego: Obstacle) -> None:
        """The ego standing in a path where lane coordinates cannot place it (off a lane, in a junction):
        points every SAMPLE_STEP_M along each nearby path are tested against the ego's inflated box."""
        dx = ego.xy[0] - self.xy[:, 0]
        dy = ego.xy[1] - self.xy[:, 1]
        radius = float(np.hypot(*ego.extent))
        reach = LOOKAHEAD_M + radius + self.extent[:, 1]
        ahead = dx * np.cos(self.yaw) + dy * np.sin(self.yaw)
        near = (dx * dx + dy * dy < reach * reach) & (ahead > -radius - self.extent[:, 0]) & self.active
        rows = np.flatnonzero(near)
        if rows.size == 0:
            return
        samples_xy, samples_yaw = self._sample_paths(rows)
        cos_e, sin_e = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
        rel_x = samples_xy[..., 0] - ego.xy[0]
        rel_y = samples_xy[..., 1] - ego.xy[1]
        inflate = (self.extent[rows, 1] + self.params.lateral_margin_m)[:, None]
        hit = (np.abs(rel_x * cos_e + rel_y * sin_e) < ego.extent[0] + inflate) & (
            np.abs(rel_y * cos_e - rel_x * sin_e) < ego.extent[1] + inflate
        )
        first = np.argmax(hit, axis=1)
        keep = hit[np.arange(len(rows)), first]
        if not keep.any():
            return
        local, first = np.flatnonzero(keep), first[keep]
        rows = rows[local]
        path_yaw = samples_yaw[local, first]
        cos_p, sin_p = np.cos(path_yaw), np.sin(path_yaw)
        offset = ego.xy[None, :] - samples_xy[local, first]
        cos_rel = cos_e * cos_p + sin_e * sin_p
        sin_rel = sin_e * cos_p - cos_e * sin_p
        half_along = ego.extent[0] * np.abs(cos_rel) + ego.extent[1] * np.abs(sin_rel)
        gaps = (
            self.sample_d[first]
            + offset[:, 0] * cos_p
            + offset[:, 1] * sin_p
            - half_along
            - self.extent[rows, 0]
        )
        gaps = np.maximum(gaps, 0.0)
        closer = gaps < self.gap[rows]
        rows = rows[closer]
        self.gap[rows] = gaps[closer]
        self.leader[rows] = self.n
        self.lead_speed[rows] = np.maximum(ego.speed_ms * cos_rel[closer], 0.0)

    def _junction_control(self, time_s: float, ego: Obstacle | None, grant: bool) -> np.ndarray:
        """Grant junction crossings first come, first served; returns each vehicle's stop-line gap.

        A vehicle asks once it is within braking distance + a margin of its next crossing. The queue head
        of each approach that is close to the line claims the crossing in arrival order: a later vehicle
        may not take a crossing that conflicts with an earlier waiting head's, so nobody starves. Nobody
        enters while a stopped vehicle beyond the junction leaves no room to clear it (gridlock).
        """
        to_line = self.next_start - (self.s + self.extent[:, 0])
        braking = self.speed**2 / (2.0 * self.idm.comfort_decel_ms2) + self.speed * self.idm.time_headway_s
        asking = self.active & (self.held[:, 1, 0] < 0) & (to_line < braking + self.params.approach_margin_m)
        line_gap = np.where(asking, np.maximum(to_line, 0.0), np.inf)
        if not grant:  # grants are decided every GRANT_EVERY_STEPS steps; stop lines hold in between
            return line_gap
        candidates = np.flatnonzero(asking)
        if candidates.size == 0:
            self.arrival[:] = np.inf
            return line_gap
        groups = self.next_group[candidates]
        leader = self.leader[candidates]
        held_flat = self.held.reshape(self.n, -1)
        follows = (leader >= 0) & (leader < self.n)
        follows[follows] = (held_flat[leader[follows]] == groups[follows, :1]).any(axis=1)
        queued = (leader >= 0) & (self.gap[candidates] < to_line[candidates]) & ~follows
        # Don't block the box: wait before the junction while the vehicle ahead beyond it leaves no room.
        rear_ahead = self.s[candidates] + self.extent[candidates, 0] + self.gap[candidates]
        room = rear_ahead - self.next_end[candidates]
        need = 2.0 * self.extent[candidates, 0] + self.idm.jam_gap_m
        no_exit = (leader >= 0) & (room < need) & (self.lead_speed[candidates] < EXIT_MOVING_MS)
        head = ~queued & (to_line[candidates] < HEAD_DISTANCE_M)
        was = self.arrival[candidates]
        self.arrival[:] = np.inf
        self.arrival[candidates] = np.where(head, np.where(np.isinf(was), time_s, was), np.inf)
        owners, cols = np.nonzero(held_flat >= 0)
        lanes = held_flat[owners, cols]
        if ego is not None and ego.connectors.size:
            owners = np.append(owners, np.full(ego.connectors.size, self.n))
            lanes = np.append(lanes, ego.connectors)
        conflict = self.table.conflict_padded
        if lanes.size:
            clash = conflict[groups[:, :, None], lanes[None, None, :]] & (
                owners[None, None, :] != candidates[:, None, None]
            )
            blocked = clash.any(axis=(1, 2))
        else:
            blocked = np.zeros(len(candidates), dtype=bool)
        if len(candidates) > 1:
            mutual = conflict[groups[:, :, None, None], groups[None, None, :, :]].any(axis=(1, 3))
        order = np.lexsort((to_line[candidates], self.arrival[candidates])).tolist()
        claimed: list[int] = []
        for idx in order:
            if queued[idx] or no_exit[idx]:  # neither may claim: nobody waits on them
                continue
            if blocked[idx] or (claimed and mutual[idx, claimed].any()):
                if head[idx]:
                    claimed.append(idx)
                continue
            claimed.append(idx)
            self._grant(int(candidates[idx]), time_s)
            line_gap[candidates[idx]] = np.inf
        return line_gap

    def _grant(self, slot: int, time_s: float) -> None:
        """Reserve the vehicle's next crossing (in its first free hold slot) and look for the one after."""
        k = 0 if self.held[slot, 0, 0] < 0 else 1
        self.held[slot, k] = self.next_group[slot]
        self.held_start[slot, k] = self.next_start[slot]
        self.held_end[slot, k] = self.next_end[slot]
        self.granted_at[slot] = time_s
        self.arrival[slot] = np.inf
        self._refresh_next_group(slot)

    def _release_grants(self) -> None:
        """Free the crossings whose vehicle's rear has left them."""
        rear = self.s - self.extent[:, 0]
        done = (self.held[:, 0, 0] >= 0) & (rear >= self.held_end[:, 0])
        for slot in np.flatnonzero(done):
            self._drop_first_hold(slot)
            if self.held[slot, 0, 0] >= 0 and rear[slot] >= self.held_end[slot, 0]:
                self._drop_first_hold(slot)

    def _revoke_stale_grants(self, time_s: float) -> None:
        """Take grants back from vehicles that stopped before reaching their crossing (let others go)."""
        stale = (
            (self.held[:, 0, 0] >= 0)
            & (self.s + self.extent[:, 0] < self.held_start[:, 0] - 0.5)
            & (self.stopped_s > self.params.grant_patience_s)
            & (time_s - self.granted_at > self.params.grant_patience_s)
        )
        for slot in np.flatnonzero(stale):
            self.held[slot] = -1
            self.held_start[slot] = -np.inf
            self.held_end[slot] = -np.inf
            self._refresh_next_group(slot)

    def _drop_first_hold(self, slot: int) -> None:
        self.held[slot, 0] = self.held[slot, 1]
        self.held_start[slot, 0] = self.held_start[slot, 1]
        self.held_end[slot, 0] = self.held_end[slot, 1]
        self.held[slot, 1] = -1
        self.held_start[slot, 1] = -np.inf
        self.held_end[slot, 1] = -np.inf

    def _detect_collisions(self, time_s: float, ego: Obstacle | None, events: dict) -> None:
        """Overlapping boxes: background pairs crash (frozen, removed later), ego contacts are reported.

        Only pairs that were within CONTACT_SLACK_M of touching before the step are tested exactly.
        """
        rows, cols = self._contact_pairs
        if rows.size == 0:
            return
        if ego is None:
            xy, yaw, ext = self.xy, self.yaw, self.extent
        else:
            xy = np.concatenate([self.xy, ego.xy[None]])
            yaw = np.append(self.yaw, ego.yaw_rad)
            ext = np.concatenate([self.extent, ego.extent[None]])
        reach = np.hypot(ext[rows, 0], ext[rows, 1]) + np.hypot(ext[cols, 0], ext[cols, 1])
        close = ((xy[rows] - xy[cols]) ** 2).sum(axis=1) < reach * reach
        if not close.any():
            return
        rows, cols = rows[close], cols[close]
        hit = boxes_overlap(xy[rows], yaw[rows], ext[rows], xy[cols], yaw[cols], ext[cols])
        for i, j in zip(rows[hit].tolist(), cols[hit].tolist(), strict=True):
            if not self.active[i] or (j < self.n and not self.active[j]):
                continue
            if j == self.n:
                events["ego_contacts"].append(i)
            elif self.crashed_until[i] == np.inf and self.crashed_until[j] == np.inf:
                events["crashes"].append((i, j))
            for k in (i, j) if j < self.n else (i,):
                if self.crashed_until[k] == np.inf:
                    self.crashed_until[k] = time_s + self.params.crash_freeze_s

    def _maintain(
        self, time_s: float, elapsed_s: float, rng: np.random.Generator, ego: Obstacle | None, events: dict
    ) -> None:
        """Respawn crashed (after their freeze), stuck and deadlocked vehicles; take back stale grants."""
        leaving = self.active & (self.crashed_until <= time_s)
        stuck = self.active & (self.stopped_s > self.params.stuck_timeout_s) & ~leaving
        events["stuck"] += int(stuck.sum())
        cyclic = self._deadlocked() & ~leaving & ~stuck
        events["deadlocks"] += int(cyclic.sum())
        for slot in np.flatnonzero(leaving | stuck | cyclic):
            self._respawn(slot, rng, ego, events)
        self._revoke_stale_grants(time_s)
        for slot in np.flatnonzero(~self.active) if not self.active.all() else ():
            if rng.random() < elapsed_s:  # retry empty slots about once a second
                self._respawn(slot, rng, ego, events)

    def _deadlocked(self) -> np.ndarray:
        """One vehicle of each cycle of stopped vehicles that each wait on the next (leader chain)."""
        waiting = (
            self.active
            & (self.stopped_s > self.params.deadlock_s)
            & (self.leader >= 0)
            & (self.leader < self.n)
            & (self.gap < DEADLOCK_GAP_M)
        )
        if waiting.sum() < 2:
            return np.zeros(self.n, dtype=bool)
        nxt = np.where(waiting, self.leader, -1)
        nxt = np.where((nxt >= 0) & waiting[np.maximum(nxt, 0)], nxt, -1)
        cur = nxt.copy()
        in_cycle = np.zeros(self.n, dtype=bool)
        for _ in range(min(self.n, 8)):
            valid = cur >= 0
            in_cycle |= valid & (cur == np.arange(self.n))
            cur = np.where(valid, nxt[np.maximum(cur, 0)], -1)
        # Keep the member with the highest id in each cycle: the latest arrival gives way.
        pick = np.zeros(self.n, dtype=bool)
        for slot in np.flatnonzero(in_cycle):
            member, best = slot, slot
            for _ in range(self.n):
                member = nxt[member]
                if member == slot:
                    break
                if self.ids[member] > self.ids[best]:
                    best = member
            pick[best] = True
        return pick

    def _respawn(self, slot: int, rng: np.random.Generator, ego: Obstacle | None, events: dict) -> None:
        ego_xy = None if ego is None else ego.xy
        self.spawn(slot, rng, ego_xy, self.params.respawn_ego_distance_m)
        events["respawned"] += 1

    def clear_around(self, xy: np.ndarray, radius: float, rng: np.random.Generator) -> None:
        """Respawn every vehicle within radius of xy elsewhere (used when the ego is teleported there)."""
        close = self.active & (((self.xy - xy) ** 2).sum(-1) < radius * radius)
        for slot in np.flatnonzero(close):
            self.spawn(slot, rng, xy, self.params.respawn_ego_distance_m)
