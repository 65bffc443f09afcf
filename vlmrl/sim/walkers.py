"""Pedestrians: walkers on the map's walkways (LaneGraph.walk_*), vectorised over walkers.

A walker is a position s along one walkway, walked forward or backward at its own pace. At a node it
takes another walkway at random: a crossing with CROSS_PROBABILITY where one starts there, else a
sidewalk. Before stepping onto a crossing it waits for a gap: no vehicle (the ego included) that could
not stop before the crossing. On a crossing it does not step towards a lane that such a vehicle is
about to reach, nor into a vehicle's box. Background vehicles yield to walkers on crossings: each
crossing lane the walker has not yet passed stands as a stop line for the vehicles driving on it
(`Walkers.vehicle_gaps`, folded into the traffic's stop-line gaps).

Python loops run only over events (a walker reaching a node, a walker waiting at a crossing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vlmrl.sim.collisions import boxes_overlap
from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.fleet import Fleet
from vlmrl.sim.traffic.interface import Obstacle

WALKER_ID_BASE = 1_000_000  # walker ids start here, above every vehicle id
WALKER_HALF_M = 0.3  # half length and half width of a walker's box (CARLA's walkers are ~0.3 m boxes)
SPEED_RANGE_MS = (1.0, 1.6)  # each walker's pace, drawn uniformly
CROSS_PROBABILITY = 0.4  # a walker at a node where a crossing starts takes it with this chance
PATIENCE_S = 40.0  # a walker waiting this long for a gap walks on along a sidewalk instead
SPACING_M = 0.5  # walkways are resampled at this step for one-look-up poses
STOP_DECEL_MS2 = 3.0  # braking a vehicle is counted on to use for a walker (a bit over IDM's comfortable)
REACTION_S = 0.5  # time a vehicle takes to start braking
GAP_MARGIN_M = 3.0  # a moving vehicle must be able to stop this far before a walker's lane crossing
MOVING_MS = 0.5  # slower vehicles see the walker in time and stop (they are no threat)
YIELD_REACH_M = 2.0  # vehicles keep yielding until a walker is this far past their lane centre line
IN_LANE_M = 1.5  # a walker this close to a lane's centre line (a car's half width + its own) is in it
NEXT_LANE_M = 2.5  # a walker on a crossing checks the lanes within this distance ahead before walking on
CONTACT_CLEARANCE_M = 0.1  # a walker does not step closer than this to a vehicle's box
STOP_MARGIN_M = 0.4  # a vehicle stopping for a walker leaves this much more room than that
CORNER_HALF_WIDTH_M = 1.1  # a vehicle's half width, for how far its front corners reach at an angle
MIN_SINE = 0.3  # lanes meeting a crossing at a shallower angle are counted as meeting it at this one
COMMITTED_M = 0.5  # a vehicle whose front is this far past where it would stop goes on (walkers wait)
PATH_COLUMNS = 6  # lanes of a vehicle's path searched for crossings (>= 55 m ahead on Town02)
_NO_HITS = np.zeros(0, dtype=np.int64)


class WalkNetwork:
    """The walkways of a LaneGraph resampled every SPACING_M, their nodes, and where crossings meet lanes.

    `hit_*` list, per crossing walkway (CSR by `hit_start`), each lane whose centre line crosses it:
    the lane, the distance along the lane and the distance along the crossing of that point.
    """

    def __init__(self, graph, table: LaneTable) -> None:
        start = graph.walk_start
        self._segments = _LaneSegments(table)
        self._lines = [graph.walk_points[start[e] : start[e + 1]] for e in range(len(graph.walk_crossing))]
        self._hits: list[list[tuple[int, float, float, float]]] = []
        nodes = np.asarray(graph.walk_nodes, dtype=np.int64).reshape(-1, 2)
        self._build(np.asarray(graph.walk_crossing, dtype=bool), nodes)

    def add_crossing(self, points: np.ndarray) -> int:
        """Append a crossing along the polyline `points` (K,2) m, with two nodes of its own (a walker
        reaching its far end stands there); returns its walkway index. For scenarios and tests."""
        line = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(line) < 2 or not np.isfinite(line).all():
            raise ValueError(f"a crossing needs two or more finite points, got {line.tolist()}")
        first = len(self.node_edges)
        self._lines.append(line)
        self._build(np.append(self.crossing, True), np.vstack([self.nodes, [[first, first + 1]]]))
        return self.n_edges - 1

    def pose(self, edge: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position (...,2) and forward heading (...) at distance s along each walkway (clamped)."""
        k = np.maximum(s, 0.0) * (1.0 / SPACING_M)
        seg = np.minimum(k.astype(np.int64), self.last_segment[edge])
        frac = np.minimum(k - seg, 1.0)
        idx = self.offset[edge] + seg
        return self.xy[idx] + self.dxy[idx] * frac[..., None], self.yaw[idx]

    def _build(self, crossing: np.ndarray, nodes: np.ndarray) -> None:
        """Every array from the walkway polylines, their crossing flags (E,) and end nodes (E,2); lane
        crossings are found for walkways new since the last build only."""
        n = len(self._lines)
        self.n_edges = n
        self.crossing = crossing  # bool (E,)
        self.nodes = nodes  # int64 (E,2)
        xy, length, counts = [], np.zeros(n), np.zeros(n, dtype=np.int64)
        for e, line in enumerate(self._lines):
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
            length[e] = arc[-1]
            k = max(2, math.ceil(arc[-1] / SPACING_M) + 1)
            along = np.minimum(np.arange(k) * SPACING_M, arc[-1])
            xy.append(np.stack([np.interp(along, arc, line[:, 0]), np.interp(along, arc, line[:, 1])], 1))
            counts[e] = k
        self.length = length  # float64 (E,) m
        self.offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)  # int64 (E,)
        self.last_segment = counts - 2  # int64 (E,) index of the last segment start within a walkway
        self.xy = np.concatenate(xy) if xy else np.zeros((0, 2))  # float64 (R,2) m, resampled points
        self.dxy = np.zeros_like(self.xy)  # float64 (R,2) m, step to the next point (0 at walkway ends)
        self.dxy[:-1] = self.xy[1:] - self.xy[:-1]
        self.dxy[self.offset + counts - 1] = 0.0
        step_yaw = np.arctan2(self.dxy[:, 1], self.dxy[:, 0])
        self.yaw = step_yaw.copy()  # float64 (R,) rad, heading walking forward (last point: the previous)
        self.yaw[self.offset + counts - 1] = step_yaw[self.offset + counts - 2]
        n_nodes = int(nodes.max()) + 1 if n else 0
        self.node_edges: list[list[int]] = [[] for _ in range(n_nodes)]
        for e in range(n):
            for node in set(nodes[e].tolist()):
                self.node_edges[node].append(e)
        ends = self.xy[self.offset + counts - 1] - self.xy[self.offset] if n else np.zeros((0, 2))
        span = np.maximum(np.hypot(ends[:, 0], ends[:, 1]), 1e-9)[:, None]
        self.unit = np.where(crossing[:, None], ends / span, 0.0)  # float64 (E,2) crossings' direction
        self.sidewalks = np.flatnonzero(~crossing)  # int64 sidewalk walkways
        weights = length[self.sidewalks]
        self.sidewalk_weight = weights / weights.sum() if weights.sum() > 0 else weights
        for e in range(len(self._hits), n):
            self._hits.append(
                self._segments.crossings_of(self.xy, self.dxy, self.offset[e], self.last_segment[e])
                if crossing[e]
                else []
            )
        self.hit_start = np.cumsum([0, *(len(h) for h in self._hits)], dtype=np.int64)  # int64 (E+1,)
        flat = [h for per_edge in self._hits for h in per_edge]
        self.hit_lane = np.array([h[0] for h in flat], dtype=np.int64)  # int64 (H,)
        self.hit_lane_s = np.array([h[1] for h in flat], dtype=np.float64)  # float64 (H,) m along the lane
        # float64 (H,) m along the crossing
        self.hit_edge_s = np.array([h[2] for h in flat], dtype=np.float64)
        # float64 (H,) m: how far before the point a vehicle's front stops so its corners clear the walker
        self.hit_clear_m = np.array([h[3] for h in flat], dtype=np.float64)
        self.hit_count = np.diff(self.hit_start)  # int64 (E,) lane crossings of each walkway
        self.edge_hits = [
            np.arange(a, b) for a, b in zip(self.hit_start[:-1], self.hit_start[1:], strict=True)
        ]


class _LaneSegments:
    """The segments of every lane's resampled centre line, for finding where a walkway crosses lanes."""

    def __init__(self, table: LaneTable) -> None:
        lane_of = np.repeat(np.arange(table.n_lanes), table.last_segment + 2)
        index_in_lane = np.arange(len(table.xy)) - table.offset[lane_of]
        starts = np.flatnonzero(index_in_lane <= table.last_segment[lane_of])  # points starting a segment
        self.start, self.step = table.xy[starts], table.dxy[starts]  # float64 (G,2) m
        self.length = np.hypot(self.step[:, 0], self.step[:, 1])  # float64 (G,) m
        self.s = index_in_lane[starts] * SPACING_M  # float64 (G,) m along the lane at the start
        self.lane = lane_of[starts]  # int64 (G,)

    def crossings_of(
        self, xy: np.ndarray, dxy: np.ndarray, offset: int, last_segment: int
    ) -> list[tuple[int, float, float, float]]:
        """(lane, m along the lane, m along the walkway, stop clearance m) where the resampled walkway
        starting at `offset` (points xy, steps dxy) crosses a lane's centre line."""
        line = xy[offset : offset + last_segment + 2]
        near = (self.length > 1e-9) & np.all(
            np.abs(self.start - line.mean(axis=0)) < np.ptp(line, axis=0) + 1.0, axis=1
        )
        start, seg, seg_len = self.start[near], self.step[near], self.length[near]
        seg_s, seg_lane = self.s[near], self.lane[near]
        found = []
        for j in range(offset, offset + last_segment + 1):
            a, d = xy[j], dxy[j]
            rel = start - a
            denom = d[0] * seg[:, 1] - d[1] * seg[:, 0]
            ok = np.abs(denom) > 1e-12
            safe = np.where(ok, denom, 1.0)
            t = (rel[:, 0] * seg[:, 1] - rel[:, 1] * seg[:, 0]) / safe  # along the walkway's step
            u = (rel[:, 0] * d[1] - rel[:, 1] * d[0]) / safe  # along the lane's segment
            step = float(np.hypot(d[0], d[1]))
            for k in np.flatnonzero(ok & (t >= 0.0) & (t < 1.0) & (u >= 0.0) & (u < 1.0)).tolist():
                cos_angle = abs(float(d @ seg[k])) / (step * float(seg_len[k]))
                along = (j - offset) * SPACING_M + float(t[k]) * step
                found.append(
                    (int(seg_lane[k]), float(seg_s[k] + u[k] * seg_len[k]), along, _clearance(cos_angle))
                )
        return found


@dataclass(frozen=True, slots=True)
class WalkerContacts:
    """Walkers touching a vehicle after a step (walker slots; vehicle slots of the fleet)."""

    vehicles: tuple[tuple[int, int], ...] = ()  # (walker slot, vehicle slot) pairs whose boxes overlap
    ego: tuple[int, ...] = ()  # walker slots overlapping the ego's box


class Walkers:
    """The walkers of one world: per-walker arrays (W,), stepped together on a WalkNetwork."""

    def __init__(self, network: WalkNetwork) -> None:
        self.net = network
        self.populate(0, np.random.default_rng(0))

    @property
    def n(self) -> int:
        """Number of walkers."""
        return len(self.ids)

    def populate(self, n: int, rng: np.random.Generator) -> None:
        """Replace all walkers by n new ones at random places on the sidewalks, walking either way."""
        net = self.net
        if n > 0 and net.sidewalks.size == 0:
            raise ValueError("this map has no sidewalks to put walkers on")
        edge = rng.choice(net.sidewalks, size=n, p=net.sidewalk_weight) if n else np.zeros(0, np.int64)
        self.ids = WALKER_ID_BASE + np.arange(n, dtype=np.int64)  # int64 (W,)
        # int64 (W,) walkway walked (while waiting: the one it arrived by)
        self.edge = np.asarray(edge, dtype=np.int64)
        self.s = rng.uniform(0.0, 1.0, n) * net.length[self.edge]  # float64 (W,) m along the walkway
        self.forward = rng.random(n) < 0.5  # bool (W,) walking towards the walkway's last point
        self.pace = rng.uniform(*SPEED_RANGE_MS, n)  # float64 (W,) m/s, walking speed
        self.speed = self.pace.copy()  # float64 (W,) m/s this step (0 while waiting or holding)
        self.target = np.full(n, -1, dtype=np.int64)  # int64 (W,) crossing waited at, -1 = walking
        self.waited_s = np.zeros(n)  # float64 (W,) s waited at the crossing
        self.extent = np.full((n, 2), WALKER_HALF_M)  # float64 (W,2) m, half length and half width
        self.heedless = np.zeros(n, dtype=bool)  # bool (W,) steps out without looking (scenarios' walkers)
        self._hits: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._update_poses()

    def place(self, edge: int, s: float, forward: bool, pace_ms: float, *, heedless: bool = False) -> int:
        """Add one walker on a walkway at s, walking forward (towards its last point) or not; its id. A
        heedless one neither waits for a gap nor holds for a vehicle that could not stop."""
        if not 0 <= edge < self.net.n_edges:
            raise ValueError(f"no walkway {edge}: the map has {self.net.n_edges}")
        self.ids = np.append(self.ids, int(self.ids.max()) + 1 if self.n else WALKER_ID_BASE)
        self.edge = np.append(self.edge, edge)
        self.s = np.append(self.s, min(max(s, 0.0), self.net.length[edge]))
        self.forward = np.append(self.forward, forward)
        self.pace = np.append(self.pace, pace_ms)
        self.speed = np.append(self.speed, pace_ms)
        self.target = np.append(self.target, -1)
        self.waited_s = np.append(self.waited_s, 0.0)
        self.extent = np.concatenate([self.extent, [[WALKER_HALF_M, WALKER_HALF_M]]])
        self.heedless = np.append(self.heedless, heedless)
        self._hits = None
        self._update_poses()
        return int(self.ids[-1])

    # ----------------------------------------------------------------------------------------- step

    def step(self, dt: float, fleet: Fleet, ego: Obstacle | None, rng: np.random.Generator) -> None:
        """Advance every walker by dt: waiting ones enter their crossing once no vehicle could fail to
        stop before it; walkers on crossings hold before a lane a vehicle is about to reach or a box."""
        if self.n == 0:
            return
        net = self.net
        waiting = np.flatnonzero(self.target >= 0)
        if waiting.size:
            self._wait(waiting, dt, fleet, ego, rng)
        walking = self.target < 0
        step = np.where(walking, self.pace * dt, 0.0)
        crossing, owner, hit, ahead = self._crossing_hits()
        if crossing.size:
            hold = self._holding(crossing, owner, hit, ahead, step[crossing], fleet, ego)
            step[crossing[hold]] = 0.0
        self.speed = step * (1.0 / dt)
        self.s += np.where(self.forward, step, -step)
        self._hits = None
        arrived = np.flatnonzero((step > 0.0) & ((self.s >= net.length[self.edge]) | (self.s <= 0.0)))
        for w in arrived.tolist():
            self._arrive(w, rng)
        self._update_poses()

    def vehicle_gaps(self, fleet: Fleet) -> np.ndarray | None:
        """Each vehicle's gap (N,) m from its front bumper to the nearest walker it must stop for (inf:
        none): a walker on a crossing blocks every lane of it that it has not passed by YIELD_REACH_M.
        None when no walker is on a crossing."""
        on, _, hit, ahead = self._crossing_hits()
        if on.size == 0:
            return None
        hit = hit[ahead > -YIELD_REACH_M]
        if hit.size == 0:
            return None
        gap = self._gaps_to(fleet, hit)
        return np.where(gap >= -COMMITTED_M, np.maximum(gap, 0.0), np.inf).min(axis=(1, 2))

    def contacts(self, fleet: Fleet, ego: Obstacle | None) -> WalkerContacts:
        """Walkers whose boxes overlap a vehicle's or the ego's now."""
        if self.n == 0:
            return WalkerContacts()
        radius = math.hypot(WALKER_HALF_M, WALKER_HALF_M)
        reach = fleet.radius() + radius
        dx = fleet.xy[None, :, 0] - self.xy[:, None, 0]
        dy = fleet.xy[None, :, 1] - self.xy[:, None, 1]
        rows, cols = ((dx * dx + dy * dy < reach * reach) & fleet.active[None, :]).nonzero()
        pairs: tuple[tuple[int, int], ...] = ()
        if rows.size:
            hit = boxes_overlap(
                self.xy[rows],
                self.yaw[rows],
                self.extent[rows],
                fleet.xy[cols],
                fleet.yaw[cols],
                fleet.extent[cols],
            )
            pairs = tuple(zip(rows[hit].tolist(), cols[hit].tolist(), strict=True))
        touching: tuple[int, ...] = ()
        if ego is not None:
            ego_reach = math.hypot(ego.extent[0], ego.extent[1]) + radius
            near = np.flatnonzero(((self.xy - ego.xy) ** 2).sum(axis=1) < ego_reach * ego_reach)
            if near.size:
                k = near.size
                hit = boxes_overlap(
                    self.xy[near],
                    self.yaw[near],
                    self.extent[near],
                    np.broadcast_to(ego.xy, (k, 2)),
                    np.full(k, ego.yaw_rad),
                    np.broadcast_to(ego.extent, (k, 2)),
                )
                touching = tuple(near[hit].tolist())
        return WalkerContacts(pairs, touching)

    # ------------------------------------------------------------------------------------ internals

    def _update_poses(self) -> None:
        xy, yaw = self.net.pose(self.edge, self.s)
        self.xy = xy  # float64 (W,2) m, box centre
        self.yaw = np.where(self.forward, yaw, yaw + math.pi)  # float64 (W,) rad, heading of motion

    def _node_ahead(self, w: int) -> int:
        """The node the walker walks towards (where a waiting walker stands)."""
        return int(self.net.nodes[self.edge[w], 1 if self.forward[w] else 0])

    def _arrive(self, w: int, rng: np.random.Generator) -> None:
        """At a node: take a crossing (wait for a gap first) with CROSS_PROBABILITY, else a sidewalk."""
        net = self.net
        node = self._node_ahead(w)
        self.s[w] = net.length[self.edge[w]] if self.forward[w] else 0.0
        options = [e for e in net.node_edges[node] if e != self.edge[w]]
        if not options and net.crossing[self.edge[w]]:  # the far end of a crossing of its own
            self.pace[w] = 0.0
            return
        options = options or [int(self.edge[w])]
        crossings = [e for e in options if net.crossing[e]]
        sidewalks = [e for e in options if not net.crossing[e]]
        if crossings and (not sidewalks or rng.random() < CROSS_PROBABILITY):
            self.target[w] = (
                crossings[int(rng.integers(len(crossings)))] if len(crossings) > 1 else crossings[0]
            )
            self.waited_s[w] = 0.0
            return
        self._enter(
            w, sidewalks[int(rng.integers(len(sidewalks)))] if len(sidewalks) > 1 else sidewalks[0], node
        )

    def _enter(self, w: int, edge: int, node: int) -> None:
        """Start walking `edge` from its end at `node`."""
        forward = bool(self.net.nodes[edge, 0] == node)
        self.edge[w] = edge
        self.forward[w] = forward
        self.s[w] = 0.0 if forward else self.net.length[edge]
        self.target[w] = -1
        self._hits = None

    def _wait(self, rows: np.ndarray, dt: float, fleet: Fleet, ego: Obstacle | None, rng) -> None:
        """Waiting walkers enter their crossing when it is clear; after PATIENCE_S they walk on instead."""
        net = self.net
        clear: dict[int, bool] = {}
        for w in rows.tolist():
            crossing = int(self.target[w])
            if crossing not in clear:
                hits = np.arange(net.hit_start[crossing], net.hit_start[crossing + 1])
                first = net.offset[crossing]
                ends = net.xy[[first, first + net.last_segment[crossing] + 1]]
                blocked = bool(self._hit_threats(fleet, hits).any())
                if not blocked and ego is not None:
                    blocked = bool(self._ego_threats(ego, ends[:1], ends[1:])[0])
                clear[crossing] = not blocked
            node = self._node_ahead(w)
            if clear[crossing] or self.heedless[w]:
                self._enter(w, crossing, node)
                continue
            self.waited_s[w] += dt
            sidewalks = [e for e in net.node_edges[node] if not net.crossing[e]]
            if self.waited_s[w] > PATIENCE_S and sidewalks:
                pick = sidewalks[int(rng.integers(len(sidewalks)))] if len(sidewalks) > 1 else sidewalks[0]
                self._enter(w, pick, node)

    def _holding(
        self,
        rows: np.ndarray,
        owner: np.ndarray,
        hit: np.ndarray,
        ahead: np.ndarray,
        step: np.ndarray,
        fleet: Fleet,
        ego: Obstacle | None,
    ) -> np.ndarray:
        """Which walkers on crossings (rows, with their lane crossings from _crossing_hits) stand this
        step (K,) bool: outside every lane, a vehicle that could not stop is about to reach a lane within
        NEXT_LANE_M ahead; or the step would bring them within CONTACT_CLEARANCE_M of a box. Inside a
        lane they walk on, out of the way."""
        k = rows.size
        in_lane = np.bincount(owner[np.abs(ahead) < IN_LANE_M], minlength=k) > 0
        hold = np.zeros(k, dtype=bool)
        looking = ~in_lane & ~self.heedless[rows]
        check = (ahead > 0.0) & (ahead <= NEXT_LANE_M) & looking[owner]
        if check.any():
            hold[owner[check][self._hit_threats(fleet, hit[check], standing=False)]] = True
        direction = np.where(self.forward[rows], 1.0, -1.0)[:, None] * self.net.unit[self.edge[rows]]
        here = self.xy[rows]
        if ego is not None and ego.speed_ms > MOVING_MS:
            hold |= looking & self._ego_threats(ego, here, here + NEXT_LANE_M * direction)
        nxt = here + step[:, None] * direction
        grown = WALKER_HALF_M + CONTACT_CLEARANCE_M
        reach = fleet.radius() + grown * math.sqrt(2.0)
        dx = fleet.xy[None, :, 0] - nxt[:, None, 0]
        dy = fleet.xy[None, :, 1] - nxt[:, None, 1]
        near_w, near_v = ((dx * dx + dy * dy < reach * reach) & fleet.active[None, :]).nonzero()
        xy, yaw, ext = fleet.xy[near_v], fleet.yaw[near_v], fleet.extent[near_v]
        if ego is not None:
            ego_reach = math.hypot(ego.extent[0], ego.extent[1]) + grown * math.sqrt(2.0)
            by_ego = np.flatnonzero(((nxt - ego.xy) ** 2).sum(axis=1) < ego_reach * ego_reach)
            if by_ego.size:
                m = by_ego.size
                near_w = np.concatenate([near_w, by_ego])
                xy = np.concatenate([xy, np.broadcast_to(ego.xy, (m, 2))])
                yaw = np.concatenate([yaw, np.full(m, ego.yaw_rad)])
                ext = np.concatenate([ext, np.broadcast_to(ego.extent, (m, 2))])
        if near_w.size:
            box = np.full((near_w.size, 2), grown)
            touch = boxes_overlap(nxt[near_w], self.yaw[rows][near_w], box, xy, yaw, ext)
            hold[near_w[touch]] = True
        return hold

    def _crossing_hits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The walkers on crossings now (K,) and the lane crossings of their crossings: owner (H,)
        position in the first array, hit (H,) index into net.hit_*, how far ahead (H,) m of the walker
        each lies (negative: behind). Cached until a walker moves or changes walkway."""
        if self._hits is None:
            net = self.net
            rows = np.flatnonzero((self.target < 0) & net.crossing[self.edge])
            edge = self.edge[rows]
            owner = np.repeat(np.arange(rows.size), net.hit_count[edge])
            hit = np.concatenate([net.edge_hits[e] for e in edge.tolist()]) if rows.size else _NO_HITS
            sign = np.where(self.forward[rows], 1.0, -1.0)
            ahead = (net.hit_edge_s[hit] - self.s[rows][owner]) * sign[owner]
            self._hits = (rows, owner, hit, ahead)
        return self._hits

    def _hit_threats(self, fleet: Fleet, hits: np.ndarray, standing: bool = True) -> np.ndarray:
        """Per lane crossing (H,) bool: a moving vehicle within its braking distance plus GAP_MARGIN_M of
        it (it could not stop for a walker there), or one over it; with `standing`, also a standing one
        over it (a walker at the kerb waits for it to leave, one out on the crossing does not: the
        vehicle waits for the walker)."""
        if hits.size == 0:
            return np.zeros(0, dtype=bool)
        gap = self._gaps_to(fleet, hits)
        braking = (fleet.speed**2 / (2.0 * STOP_DECEL_MS2) + fleet.speed * REACTION_S)[:, None, None]
        moving = (fleet.speed > MOVING_MS)[:, None, None]
        passed = 2.0 * fleet.extent[:, 0, None, None] + self.net.hit_clear_m[hits] + WALKER_HALF_M
        on_it = (gap < 0.0) & (gap > -passed)  # its front beyond the stop point, its rear not past
        if not standing:
            on_it &= moving
        return np.asarray((on_it | (moving & (gap >= 0.0) & (gap < braking + GAP_MARGIN_M))).any(axis=(0, 1)))

    @staticmethod
    def _ego_threats(ego: Obstacle, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Per segment a-b (K,2) bool (K,): the moving ego heads towards it and is within its braking
        distance plus GAP_MARGIN_M of it."""
        if ego.speed_ms <= MOVING_MS:
            return np.zeros(len(a), dtype=bool)
        ab = b - a
        t = np.clip(((ego.xy - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-9), 0.0, 1.0)
        to = a + t[:, None] * ab - ego.xy
        distance = np.hypot(to[:, 0], to[:, 1])
        towards = to[:, 0] * math.cos(ego.yaw_rad) + to[:, 1] * math.sin(ego.yaw_rad) > 0.0
        braking = ego.speed_ms**2 / (2.0 * STOP_DECEL_MS2) + ego.speed_ms * REACTION_S
        return (towards | (distance == 0.0)) & (
            distance - ego.extent[0] - WALKER_HALF_M < braking + GAP_MARGIN_M
        )

    def _gaps_to(self, fleet: Fleet, hits: np.ndarray) -> np.ndarray:
        """Gap (N,C,H) m from each vehicle's front bumper to where it stops for a walker at each lane
        crossing (hit_clear_m before it), along the first PATH_COLUMNS lanes of its path (inf where the
        lane is not there; negative once the front is past that place)."""
        net = self.net
        path = fleet.path[:, :PATH_COLUMNS, None]
        along = fleet.path_start[:, :PATH_COLUMNS, None] + net.hit_lane_s[hits] - fleet.s[:, None, None]
        gap = along - fleet.extent[:, 0, None, None] - net.hit_clear_m[hits]
        return np.where((path == net.hit_lane[hits]) & fleet.active[:, None, None], gap, np.inf)


def _clearance(cos_angle: float) -> float:
    """How far (m) before a lane crossing a vehicle's front must stop for its front corners to stay
    CONTACT_CLEARANCE_M + STOP_MARGIN_M clear of a walker there, the lane meeting the crossing at an angle
    whose cosine (between their directions) is given (0: square)."""
    sine = max(math.sqrt(max(1.0 - cos_angle * cos_angle, 0.0)), MIN_SINE)
    return (WALKER_HALF_M + CONTACT_CLEARANCE_M + STOP_MARGIN_M + CORNER_HALF_WIDTH_M * cos_angle) / sine
