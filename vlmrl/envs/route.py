"""Following one planned route: progress along it, lateral offset and heading error, the waypoints ahead.

The ego is projected onto the route polyline within a short window ahead of its last projection, so
progress never jumps to a later part of a route that passes nearby, and never goes backwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SEARCH_WINDOW = 40  # segments (about 1 m each) examined ahead of the current one
FINISH_MARGIN_M = 1.0  # the route counts as finished this close (along the route) to its end
N_WAYPOINTS = 15


@dataclass
class RouteProjection:
    """Where the ego is relative to the route."""

    segment: int  # index of the route segment [segment, segment + 1] the ego is on
    progress_m: float  # distance along the route to the ego's foot point
    lateral_offset_m: float  # signed, + = right of the route
    route_yaw_rad: float  # route heading at the foot point
    distance_to_end_m: float  # straight-line distance from the ego to the final waypoint


class RouteTracker:
    """Tracks the ego along one route (waypoints (K,2) at about 1 m, headings (K,))."""

    def __init__(self, waypoints: np.ndarray, yaw_rad: np.ndarray) -> None:
        if len(waypoints) < 2:
            raise ValueError("a route needs at least two waypoints")
        self.waypoints = np.asarray(waypoints, dtype=np.float64)
        self.yaw_rad = np.asarray(yaw_rad, dtype=np.float64)
        steps = np.diff(self.waypoints, axis=0)
        self._seg_len = np.linalg.norm(steps, axis=1)
        self._seg_dir = steps / np.maximum(self._seg_len, 1e-9)[:, None]
        self._seg_yaw = np.arctan2(self._seg_dir[:, 1], self._seg_dir[:, 0])
        self._cum = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length_m = float(self._cum[-1])
        self.segment = 0
        self._projection: RouteProjection | None = None

    @property
    def projection(self) -> RouteProjection:
        """Where the ego was at the last update()."""
        if self._projection is None:
            raise RuntimeError("RouteTracker.update() has not been called yet")
        return self._projection

    @property
    def progress(self) -> float:
        """Fraction of the route done, in [0, 1] (1 once finished, i.e. within FINISH_MARGIN_M of the end)."""
        if self._projection is None or self.length_m <= 0:
            return 0.0
        if self.finished:
            return 1.0
        return min(max(self._projection.progress_m / self.length_m, 0.0), 1.0)

    @property
    def finished(self) -> bool:
        """True once the ego is within FINISH_MARGIN_M (along the route) of its end."""
        return self._projection is not None and self._projection.progress_m >= self.length_m - FINISH_MARGIN_M

    def update(self, ego_xy: np.ndarray) -> RouteProjection:
        """Project the ego onto the route (never behind its last projection)."""
        lo = self.segment
        hi = min(lo + SEARCH_WINDOW, len(self._seg_len))
        start = self.waypoints[lo:hi]
        rel = ego_xy[None, :] - start
        along = np.einsum("ij,ij->i", rel, self._seg_dir[lo:hi])
        t = np.clip(along, 0.0, self._seg_len[lo:hi])
        foot = start + t[:, None] * self._seg_dir[lo:hi]
        dist = np.linalg.norm(ego_xy[None, :] - foot, axis=1)
        best = int(np.argmin(dist))
        self.segment = lo + best
        direction = self._seg_dir[self.segment]
        offset = ego_xy - foot[best]
        lateral = float(-direction[1] * offset[0] + direction[0] * offset[1])
        self._projection = RouteProjection(
            segment=self.segment,
            progress_m=float(self._cum[self.segment] + t[best]),
            lateral_offset_m=lateral,
            route_yaw_rad=float(self._seg_yaw[self.segment]),
            distance_to_end_m=math.hypot(*(ego_xy - self.waypoints[-1])),
        )
        return self._projection

    def ahead(self, n: int = N_WAYPOINTS) -> np.ndarray:
        """The next n waypoints after the ego (world frame), padded by repeating the last step (linear extrapolation)."""
        first = self.segment + 1
        points = self.waypoints[first : first + n]
        missing = n - len(points)
        if missing > 0:
            last = self.waypoints[-1]
            step = self.waypoints[-1] - self.waypoints[-2]
            extra = last[None, :] + step[None, :] * np.arange(1, missing + 1)[:, None]
            points = np.concatenate([points, extra])
        return points

    def window(self, behind: int, ahead: int) -> np.ndarray:
        """Waypoints from `behind` before the ego's segment to `ahead` after it (for drawing)."""
        return self.waypoints[max(self.segment - behind, 0) : self.segment + ahead + 1]

    def point_at(self, distance_m: float) -> np.ndarray:
        """World point `distance_m` further along the route than the ego's foot point (clamped at the end)."""
        base = self._projection.progress_m if self._projection is not None else 0.0
        s = min(max(base + distance_m, 0.0), self.length_m)
        return np.array(
            [np.interp(s, self._cum, self.waypoints[:, 0]), np.interp(s, self._cum, self.waypoints[:, 1])]
        )
