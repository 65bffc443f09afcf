"""The compiled road network: driving lanes as flat numpy arrays, plus vectorised position queries."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from vlmrl.core.geometry import wrap_angle

# Neighbour counts tried in turn, when a heading is given, to find the nearest point whose lane agrees with it.
NEAREST_CANDIDATES = (16, 64, 256)


@dataclass(frozen=True)
class Nearest:
    """Result of `LaneGraph.nearest` for N query positions."""

    lane: np.ndarray  # int64 (N,)
    point: np.ndarray  # int64 (N,) index into LaneGraph.points
    s: np.ndarray  # float64 (N,) distance along the lane, m
    lateral_offset_m: np.ndarray  # float64 (N,) signed, + = right of the lane centre (CARLA frame)
    distance_m: np.ndarray  # float64 (N,) distance to the lane centre line


@dataclass(eq=False)
class LaneGraph:
    """Driving lanes (one per CARLA topology lane) with centre polylines stored flat in CSR layout.

    Points of lane i are `points[lane_start[i]:lane_start[i + 1]]`, ordered along the driving direction.
    """

    name: str
    lane_start: np.ndarray  # int64 (L+1,)
    points: np.ndarray  # float64 (P,2)
    point_yaw: np.ndarray  # float64 (P,) radians, from +x toward +y
    point_s: np.ndarray  # float64 (P,) m from the lane start
    point_width: np.ndarray  # float64 (P,) m
    point_lane: np.ndarray  # int64 (P,)
    lane_length_m: np.ndarray  # float64 (L,)
    lane_junction: np.ndarray  # int64 (L,) junction id, -1 outside junctions
    lane_left_marking: np.ndarray  # int8 (L,) MarkingType
    lane_right_marking: np.ndarray  # int8 (L,) MarkingType
    lane_road_id: np.ndarray  # int64 (L,) OpenDRIVE road id
    lane_section_id: np.ndarray  # int64 (L,) index of the lane section within its road
    lane_lane_id: np.ndarray  # int64 (L,) OpenDRIVE lane id
    lane_option: np.ndarray  # int8 (L,) RoadOption of driving the lane: LEFT/RIGHT/STRAIGHT for connectors
    successor_start: np.ndarray  # int64 (L+1,) CSR offsets into successor_index
    successor_index: np.ndarray  # int64 (E,)
    left_neighbor: np.ndarray  # int64 (L,) same-direction lane a lane change may go to, -1 if none
    right_neighbor: np.ndarray  # int64 (L,)
    conflicts: np.ndarray  # int64 (K,2) pairs i<j of connectors of one junction whose paths cross or merge
    signals: np.ndarray  # float64 (S,3) traffic lights x, y, yaw_deg
    signal_ids: np.ndarray  # str (S,) OpenDRIVE signal ids
    # int64 (Q,2) rows (signal index, lane index): the junction connectors whose entry each light governs;
    # the stop line lies across the connector's start (s = 0)
    signal_lanes: np.ndarray
    signal_group: np.ndarray  # int64 (S,) group of lights that turn green together (an OpenDRIVE controller);
    # numbers ascend in each junction's turn order
    signal_junction: np.ndarray  # int64 (S,) junction id whose groups take turns, -1 if none
    spawn_points: np.ndarray  # float64 (M,3) x, y, yaw_deg
    spawn_lane: np.ndarray  # int64 (M,)
    spawn_s: np.ndarray  # float64 (M,)
    # Walkways (sidewalks, road crossings), CSR: walkway e is walk_points[walk_start[e] : walk_start[e + 1]]
    walk_start: np.ndarray  # int64 (E+1,) offsets into walk_points
    walk_points: np.ndarray  # float64 (WP,2) m, centre lines at <= 1 m spacing
    walk_crossing: np.ndarray  # bool (E,) the walkway crosses a road: walkers wait for a gap to enter it
    walk_nodes: np.ndarray  # int64 (E,2) node at a walkway's first and last point (where walkways meet)
    successors: list[list[int]] = field(init=False, repr=False)
    predecessors: list[list[int]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n_lanes = len(self.lane_length_m)
        self.successors = [
            self.successor_index[self.successor_start[i] : self.successor_start[i + 1]].tolist()
            for i in range(n_lanes)
        ]
        self.predecessors = [[] for _ in range(n_lanes)]
        for lane, successors in enumerate(self.successors):
            for successor in successors:
                self.predecessors[successor].append(lane)

    @property
    def n_lanes(self) -> int:
        """Number of driving lanes."""
        return len(self.lane_length_m)

    @property
    def n_junctions(self) -> int:
        """Number of distinct junctions that own at least one lane."""
        return len(np.unique(self.lane_junction[self.lane_junction >= 0]))

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """xmin, ymin, xmax, ymax of all lane points."""
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @cached_property
    def _tree(self):
        """k-d tree over all lane points, built on first use (scipy is imported only then)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.points)

    def lane_points(self, lane: int) -> np.ndarray:
        """Centre points (K, 2) of one lane, in driving order."""
        return self.points[self.lane_start[lane] : self.lane_start[lane + 1]]

    def nearest(self, xy: np.ndarray, yaw_rad: np.ndarray | None = None) -> Nearest:
        """Nearest lane-centre point of each position; with headings, prefer lanes agreeing within 90 degrees."""
        query = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _, point = self._tree.query(query, k=1)
        if yaw_rad is not None:
            yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=np.float64).reshape(-1), (len(query),))
            wrong_way = np.flatnonzero(np.cos(self.point_yaw[point] - yaw) <= 0.0)
            if len(wrong_way):
                point[wrong_way] = self._agreeing_point(query[wrong_way], yaw[wrong_way], point[wrong_way])
        return self._project(query, np.asarray(point, dtype=np.int64))

    def _agreeing_point(self, query: np.ndarray, yaw: np.ndarray, fallback: np.ndarray) -> np.ndarray:
        """The closest point whose heading agrees, searched among ever more neighbours; else `fallback`."""
        chosen = fallback.copy()
        pending = np.arange(len(query))
        for k in NEAREST_CANDIDATES:
            k = min(k, len(self.points))
            _, candidates = self._tree.query(query[pending], k=k)
            candidates = candidates.reshape(len(pending), k)
            agrees = np.cos(self.point_yaw[candidates] - yaw[pending, None]) > 0.0
            found = agrees.any(axis=1)
            chosen[pending[found]] = candidates[found, np.argmax(agrees[found], axis=1)]
            pending = pending[~found]
            if not len(pending) or k == len(self.points):
                break
        return chosen

    def _project(self, query: np.ndarray, point: np.ndarray) -> Nearest:
        """Project each position onto the closer of the two polyline segments around its nearest point."""
        lane = self.point_lane[point]
        first, last = self.lane_start[lane], self.lane_start[lane + 1] - 1
        # Row 0: the segment ending at the point; row 1: the segment starting there (degenerate at lane ends).
        seg_a = np.stack([np.maximum(point - 1, first), point])
        seg_b = np.stack([point, np.minimum(point + 1, last)])
        ax, ay = self.points[seg_a, 0], self.points[seg_a, 1]
        dx, dy = self.points[seg_b, 0] - ax, self.points[seg_b, 1] - ay
        rx, ry = query[:, 0] - ax, query[:, 1] - ay
        t = np.clip((rx * dx + ry * dy) / np.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
        ex, ey = rx - t * dx, ry - t * dy  # from the foot of the perpendicular to the query
        dist2 = ex * ex + ey * ey
        pick = (dist2[1] < dist2[0]).astype(np.intp)
        cols = np.arange(len(query))
        a, b, t = seg_a[pick, cols], seg_b[pick, cols], t[pick, cols]
        ex, ey = ex[pick, cols], ey[pick, cols]
        nearest_point = np.where(t < 0.5, a, b)
        yaw = self.point_yaw[nearest_point]
        return Nearest(
            lane=lane,
            point=nearest_point,
            s=self.point_s[a] + t * (self.point_s[b] - self.point_s[a]),
            lateral_offset_m=ey * np.cos(yaw) - ex * np.sin(yaw),  # component along the right normal
            distance_m=np.sqrt(ex * ex + ey * ey),
        )

    def lane_point(self, lane: int, s: float) -> tuple[np.ndarray, float]:
        """Interpolated position (2,) and heading (radians) at distance s along a lane (clamped to it)."""
        lo, hi = self.lane_start[lane], self.lane_start[lane + 1]
        lane_s = self.point_s[lo:hi]
        x = np.interp(s, lane_s, self.points[lo:hi, 0])
        y = np.interp(s, lane_s, self.points[lo:hi, 1])
        yaw = np.interp(s, lane_s, np.unwrap(self.point_yaw[lo:hi]))
        return np.array([x, y]), float(wrap_angle(yaw))

    def arrays(self) -> dict[str, np.ndarray]:
        """Every stored array by field name (what the disk cache holds)."""
        return {
            f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init and f.name != "name"
        }

    @classmethod
    def from_arrays(cls, name: str, arrays: dict[str, np.ndarray]) -> LaneGraph:
        """A graph rebuilt from `arrays()` output (the disk cache's inverse)."""
        return cls(
            name=name,
            **{f.name: arrays[f.name] for f in dataclasses.fields(cls) if f.init and f.name != "name"},
        )
