"""Per-lane arrays the traffic step reads: lanes resampled at a fixed spacing, curve speeds, conflicts.

Everything here is computed once per map so that placing N vehicles at (lane, s) is a handful of
vectorised look-ups (index = s / spacing) with no per-vehicle search.
"""

from __future__ import annotations

import math

import numpy as np

SPACING_M = 0.5  # resampling step along every lane
CURVE_WINDOW_M = 2.0  # heading change is measured over +- this distance to estimate curvature
CONFLICT_CLEARANCE_M = 2.6  # connector centre lines closer than this cannot be used at the same time
SHARED_START_M = 0.75  # connectors whose first points are this close start from one lane (a diverge)
SIBLING_CLEARANCE_M = 2.0  # diverging lanes share the road until their centre lines are this far apart
ADVISORY_LOOKAHEAD_M = 25.0  # curves this far ahead on a lane lower the speed advised before them
ADVISORY_DECEL_MS2 = 2.0  # deceleration assumed when slowing down for a curve ahead (here and by traffic)


class LaneTable:
    """Lanes of a LaneGraph resampled every SPACING_M with heading, curve speed limit and conflicts."""

    def __init__(self, graph, max_lateral_accel_ms2: float = 2.0, max_speed_ms: float = 30.0) -> None:
        self.n_lanes = len(graph.lane_length_m)
        self.length = np.asarray(graph.lane_length_m, dtype=np.float64)
        self.junction = np.asarray(graph.lane_junction, dtype=np.int64)
        self.is_connector = self.junction >= 0
        counts = np.maximum(np.ceil(self.length / SPACING_M).astype(np.int64) + 1, 2)
        self.offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.last_segment = counts - 2  # index of the last segment start within a lane
        xy, yaw, cap = [], [], []
        for lane in range(self.n_lanes):
            lo, hi = graph.lane_start[lane], graph.lane_start[lane + 1]
            s_src = graph.point_s[lo:hi]
            s_new = np.minimum(np.arange(counts[lane]) * SPACING_M, self.length[lane])
            unwrapped = np.unwrap(graph.point_yaw[lo:hi])
            lane_yaw = np.interp(s_new, s_src, unwrapped)
            xy.append(
                np.stack(
                    [
                        np.interp(s_new, s_src, graph.points[lo:hi, 0]),
                        np.interp(s_new, s_src, graph.points[lo:hi, 1]),
                    ],
                    1,
                )
            )
            yaw.append(lane_yaw)
            cap.append(_curve_speed(s_src, unwrapped, s_new, max_lateral_accel_ms2, max_speed_ms))
        self.xy = np.concatenate(xy)
        self.yaw = np.concatenate(yaw)
        # Step to the next point (the last point of a lane steps nowhere), for one-op interpolation.
        self.dxy = np.zeros_like(self.xy)
        self.dxy[:-1] = self.xy[1:] - self.xy[:-1]
        self.dyaw = np.zeros_like(self.yaw)
        self.dyaw[:-1] = self.yaw[1:] - self.yaw[:-1]
        self.curve_speed = np.concatenate(cap)
        self.advisory = _advisory_speed(self.curve_speed, self.offset, counts)
        self.siblings, self.sibling_overlap = _siblings(self)
        self.live = _live_lanes(graph.successors, self.n_lanes)
        self.live_successors = [[b for b in graph.successors[a] if self.live[b]] for a in range(self.n_lanes)]
        self.conflict = self._conflict_matrix(graph)
        # One extra all-False row/column, so that index -1 (padding in lane groups) never conflicts.
        self.conflict_padded = np.zeros((self.n_lanes + 1, self.n_lanes + 1), dtype=bool)
        self.conflict_padded[:-1, :-1] = self.conflict

    def locate(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index of the resampled point at or before (lane, s) and the fraction (0..1) to the next one."""
        k = np.maximum(s, 0.0) * (1.0 / SPACING_M)
        seg = np.minimum(k.astype(np.int64), self.last_segment[lane])
        frac = np.minimum(k - seg, 1.0)
        return self.offset[lane] + seg, frac

    def pose(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line position (...,2) and heading (...) at distance s along each lane (clamped)."""
        idx, frac = self.locate(lane, s)
        return self.xy[idx] + self.dxy[idx] * frac[..., None], self.yaw[idx] + self.dyaw[idx] * frac

    def lane_xy(self, lane: int) -> np.ndarray:
        """Resampled centre line of one lane (n,2)."""
        return self.xy[self.offset[lane] : self.offset[lane] + self.last_segment[lane] + 2]

    def _conflict_matrix(self, graph) -> np.ndarray:
        """(L,L) bool: connectors that may not be driven at once (crossing or merging, never diverging).

        The map's conflict table is the base; connectors whose centre lines come within
        CONFLICT_CLEARANCE_M of each other away from a shared start are added, so merges and near misses
        that the table may not list still make vehicles yield.
        """
        conflict = np.zeros((self.n_lanes, self.n_lanes), dtype=bool)
        pairs = np.asarray(graph.conflicts, dtype=np.int64).reshape(-1, 2)
        conflict[pairs[:, 0], pairs[:, 1]] = True
        conflict[pairs[:, 1], pairs[:, 0]] = True
        connectors = np.nonzero(self.is_connector)[0]
        lines = {int(c): self.lane_xy(int(c)) for c in connectors}
        boxes = np.array([[*lines[int(c)].min(0), *lines[int(c)].max(0)] for c in connectors]).reshape(-1, 4)
        for ia, a in enumerate(connectors):
            near = (boxes[:, 0] <= boxes[ia, 2] + CONFLICT_CLEARANCE_M) & (
                boxes[:, 2] >= boxes[ia, 0] - CONFLICT_CLEARANCE_M
            )
            near &= (boxes[:, 1] <= boxes[ia, 3] + CONFLICT_CLEARANCE_M) & (
                boxes[:, 3] >= boxes[ia, 1] - CONFLICT_CLEARANCE_M
            )
            for b in connectors[near]:
                if b <= a or conflict[a, b]:
                    continue
                if _paths_conflict(lines[int(a)], lines[int(b)]):
                    conflict[a, b] = conflict[b, a] = True
        return conflict


def _curve_speed(
    s_src: np.ndarray, yaw: np.ndarray, s_new: np.ndarray, max_lat: float, max_speed: float
) -> np.ndarray:
    """Speed whose lateral acceleration on the local curvature stays below max_lat, at each s_new."""
    ahead = np.interp(s_new + CURVE_WINDOW_M, s_src, yaw)
    behind = np.interp(s_new - CURVE_WINDOW_M, s_src, yaw)
    span = np.minimum(s_new + CURVE_WINDOW_M, s_src[-1]) - np.maximum(s_new - CURVE_WINDOW_M, s_src[0])
    curvature = np.abs(ahead - behind) / np.maximum(span, 1e-3)
    return np.minimum(max_speed, np.sqrt(max_lat / np.maximum(curvature, 1e-6)))


def _advisory_speed(curve_speed: np.ndarray, offset: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Highest speed at each point from which every curve within ADVISORY_LOOKAHEAD_M on the same lane
    can still be taken, braking at ADVISORY_DECEL_MS2."""
    lane_of = np.repeat(np.arange(len(counts)), counts)
    last = (offset + counts - 1)[lane_of]
    advisory = curve_speed.copy()
    index = np.arange(len(curve_speed))
    for step in range(1, int(ADVISORY_LOOKAHEAD_M / SPACING_M) + 1):
        ahead = np.minimum(index + step, last)
        reachable = np.sqrt(curve_speed[ahead] ** 2 + 2.0 * ADVISORY_DECEL_MS2 * SPACING_M * (ahead - index))
        np.minimum(advisory, reachable, out=advisory)
    return advisory


def _siblings(table: LaneTable) -> tuple[np.ndarray, np.ndarray]:
    """For each lane, the other lanes that start at the same point (diverging connectors) and for how
    many metres their centre lines stay within SIBLING_CLEARANCE_M: (L, S) lane indices (-1 padded)
    and (L, S) lengths."""
    starts = table.xy[table.offset]
    found: list[list[tuple[int, float]]] = [[] for _ in range(table.n_lanes)]
    for a in range(table.n_lanes):
        close = np.flatnonzero(np.linalg.norm(starts - starts[a], axis=1) < SHARED_START_M)
        line_a = table.lane_xy(a)
        for b in close:
            if b == a:
                continue
            line_b = table.lane_xy(int(b))
            dist = np.linalg.norm(line_a[:, None, :] - line_b[None, :, :], axis=-1).min(axis=1)
            apart = np.flatnonzero(dist > SIBLING_CLEARANCE_M)
            shared = (apart[0] if apart.size else len(line_a)) * SPACING_M
            found[a].append((int(b), float(shared)))
    width = max(1, max(len(f) for f in found))
    lanes = np.full((table.n_lanes, width), -1, dtype=np.int64)
    lengths = np.zeros((table.n_lanes, width))
    for a, entries in enumerate(found):
        for k, (sibling, shared) in enumerate(entries):
            lanes[a, k], lengths[a, k] = sibling, shared
    return lanes, lengths


def _live_lanes(successors: list[list[int]], n_lanes: int) -> np.ndarray:
    """Lanes from which a vehicle can drive forever (dead ends pruned repeatedly)."""
    live = np.ones(n_lanes, dtype=bool)
    changed = True
    while changed:
        changed = False
        for lane in range(n_lanes):
            if live[lane] and not any(live[b] for b in successors[lane]):
                live[lane] = False
                changed = True
    return live


def _paths_conflict(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two centre lines come close anywhere except along a common first stretch (a diverge)."""
    dist = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    close_a = dist.min(axis=1) < CONFLICT_CLEARANCE_M
    close_b = dist.min(axis=0) < CONFLICT_CLEARANCE_M
    if np.linalg.norm(a[0] - b[0]) < SHARED_START_M:
        close_a = close_a[np.argmin(close_a) :] if not close_a.all() else close_a[:0]
        close_b = close_b[np.argmin(close_b) :] if not close_b.all() else close_b[:0]
    return bool(close_a.any() or close_b.any())


class DrivableMask:
    """Raster of where a vehicle centre is on the road: within half a lane width + margin of a centre line.

    Built once from the resampled lanes (a nearest-centre-point query per cell), so the per-step
    off-road test is one array look-up.
    """

    def __init__(self, graph, table: LaneTable, margin_m: float, cell_m: float = 0.5) -> None:
        from scipy.spatial import cKDTree

        half_width = np.concatenate(
            [
                0.5
                * np.interp(
                    np.minimum(np.arange(table.last_segment[lane] + 2) * SPACING_M, table.length[lane]),
                    graph.point_s[graph.lane_start[lane] : graph.lane_start[lane + 1]],
                    graph.point_width[graph.lane_start[lane] : graph.lane_start[lane + 1]],
                )
                for lane in range(table.n_lanes)
            ]
        )
        reach = float(half_width.max()) + margin_m
        self.margin_m = margin_m
        self.cell_m = cell_m
        self.origin = table.xy.min(axis=0) - reach - cell_m
        size = np.ceil((table.xy.max(axis=0) + reach + cell_m - self.origin) / cell_m).astype(np.int64)
        gx, gy = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")
        centres = self.origin + (np.stack([gx.ravel(), gy.ravel()], axis=1) + 0.5) * cell_m
        dist, idx = cKDTree(table.xy).query(centres, distance_upper_bound=reach + cell_m)
        found = np.isfinite(dist)
        on_road = np.zeros(len(centres), dtype=bool)
        on_road[found] = dist[found] <= half_width[idx[found]] + margin_m
        self.mask = on_road.reshape(size[0], size[1])

    def on_road(self, x: float, y: float) -> bool:
        """Whether the point (x, y) is within the drivable area (outside the raster is off-road)."""
        i = int((x - self.origin[0]) // self.cell_m)
        j = int((y - self.origin[1]) // self.cell_m)
        return 0 <= i < self.mask.shape[0] and 0 <= j < self.mask.shape[1] and bool(self.mask[i, j])


class ConnectorIndex:
    """Which junction connector lanes a point stands on (the ego's, so traffic yields to it): connectors
    whose centre line passes within radius_m of the point's cell, precomputed per cell_m cell."""

    def __init__(self, table: LaneTable, radius_m: float = 2.0, cell_m: float = 1.0) -> None:
        self.cell_m = cell_m
        self.cells: dict[tuple[int, int], np.ndarray] = {}
        connectors = np.flatnonzero(table.is_connector)
        if connectors.size == 0:
            return
        xy = np.concatenate([table.lane_xy(int(lane)) for lane in connectors])
        owner = np.concatenate([np.full(len(table.lane_xy(int(lane))), lane) for lane in connectors])
        reach = radius_m + cell_m
        lo = np.floor((xy.min(axis=0) - reach) / cell_m).astype(np.int64)
        hi = np.ceil((xy.max(axis=0) + reach) / cell_m).astype(np.int64)
        gx, gy = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
        cells = np.stack([gx.ravel(), gy.ravel()], axis=1)
        from scipy.spatial import cKDTree

        hits = cKDTree(xy).query_ball_point((cells + 0.5) * cell_m, r=radius_m)
        for cell, points in zip(cells.tolist(), hits, strict=True):
            if points:
                self.cells[(cell[0], cell[1])] = np.unique(owner[points])

    def lanes_at(self, x: float, y: float) -> np.ndarray:
        """Connector lanes at (x, y) (an empty array outside junctions)."""
        return self.cells.get((int(x // self.cell_m), int(y // self.cell_m)), _NO_LANES)


_NO_LANES = np.empty(0, dtype=np.int64)


class LaneLocator:
    """Finds the lane a box drives along (heading within ALIGN_DEG, centre within ALIGN_OFFSET_M of the
    lane's centre line) from a grid of candidate lane points built once, so traffic can treat the ego
    as a vehicle on a lane."""

    ALIGN_DEG = 30.0
    ALIGN_OFFSET_M = 1.2
    CANDIDATES = 6

    def __init__(self, table: LaneTable, cell_m: float = 1.0) -> None:
        from scipy.spatial import cKDTree

        self.table = table
        self.cell_m = cell_m
        reach = self.ALIGN_OFFSET_M + cell_m
        self.origin = table.xy.min(axis=0) - reach
        size = np.ceil((table.xy.max(axis=0) + reach - self.origin) / cell_m).astype(np.int64) + 1
        gx, gy = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")
        centres = self.origin + (np.stack([gx.ravel(), gy.ravel()], axis=1) + 0.5) * cell_m
        k = min(self.CANDIDATES, len(table.xy))
        dist, idx = cKDTree(table.xy).query(centres, k=k, distance_upper_bound=reach + cell_m)
        idx = np.where(np.isfinite(dist), idx, -1).reshape(size[0], size[1], k)
        self.candidates = idx.astype(np.int32)
        self.point_lane = np.repeat(np.arange(table.n_lanes), table.last_segment + 2)
        self.cos_align = math.cos(math.radians(self.ALIGN_DEG))
        self._points = list(
            zip(
                table.xy[:, 0].tolist(),
                table.xy[:, 1].tolist(),
                np.cos(table.yaw).tolist(),
                np.sin(table.yaw).tolist(),
                strict=True,
            )
        )

    def locate(self, x: float, y: float, yaw_rad: float) -> tuple[int, float]:
        """(lane, s) of the lane the pose drives along, or (-1, 0.0). Plain Python over a handful of
        candidates: cheaper than numpy calls at this size."""
        i = int((x - self.origin[0]) // self.cell_m)
        j = int((y - self.origin[1]) // self.cell_m)
        if not (0 <= i < self.candidates.shape[0] and 0 <= j < self.candidates.shape[1]):
            return -1, 0.0
        best, best_score, best_along = -1, math.inf, 0.0
        cos_yaw, sin_yaw = math.cos(yaw_rad), math.sin(yaw_rad)
        for point in self.candidates[i, j].tolist():
            if point < 0:
                break
            px, py, pc, ps = self._points[point]
            if pc * cos_yaw + ps * sin_yaw <= self.cos_align:
                continue
            dx, dy = x - px, y - py
            along = dx * pc + dy * ps
            across = abs(dy * pc - dx * ps)
            score = across + 0.1 * abs(along)
            if across < self.ALIGN_OFFSET_M and score < best_score:
                best, best_score, best_along = point, score, along
        if best < 0:
            return -1, 0.0
        lane = int(self.point_lane[best])
        s = (best - int(self.table.offset[lane])) * SPACING_M + best_along
        return lane, min(max(s, 0.0), float(self.table.length[lane]))
