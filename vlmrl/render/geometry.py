"""Ego-centric, heading-up view geometry shared by the BEV masks and the RGB frame.

World frame = CARLA's (x forward/east, y right/south, yaw from +x toward +y). In a view image the
ego's forward direction points up (toward row 0) and the ego's right points right (toward larger
columns), so a map raster (column = x, row = y) and a view never need a mirror, only a rotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ViewSpec:
    """A square heading-up view: `size_px` pixels at `pixels_per_m`, the ego `behind_px` rows above the bottom."""

    size_px: int
    pixels_per_m: float
    behind_px: int

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """(column, row) of the ego's centre in pixel-centre coordinates."""
        return (self.size_px - 1) / 2.0, self.size_px - self.behind_px - 0.5

    @property
    def ahead_m(self) -> float:
        """Metres of road the view shows ahead of the ego's centre."""
        return (self.size_px - self.behind_px) / self.pixels_per_m

    @property
    def behind_m(self) -> float:
        """Metres the view shows behind the ego's centre."""
        return self.behind_px / self.pixels_per_m

    @property
    def half_width_m(self) -> float:
        """Metres the view shows to each side of the ego's centre."""
        return self.size_px / 2.0 / self.pixels_per_m

    @property
    def reach_m(self) -> float:
        """Radius around the ego that contains the whole view (for culling)."""
        return float(np.hypot(max(self.ahead_m, self.behind_m), self.half_width_m))


def world_to_view(spec: ViewSpec, ego_xy: np.ndarray, ego_yaw_rad: float) -> np.ndarray:
    """2x3 affine matrix mapping world (x, y) to view (column, row)."""
    c, s = np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)
    k = spec.pixels_per_m
    u0, v0 = spec.ego_pixel
    # column = u0 + k * (d . right), right = (-s, c); row = v0 - k * (d . forward), forward = (c, s)
    linear = np.array([[-s * k, c * k], [-c * k, -s * k]])
    offset = np.array([u0, v0]) - linear @ np.asarray(ego_xy, dtype=np.float64)
    return np.hstack([linear, offset[:, None]])


def apply_affine(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 2x3 affine matrix to points of shape (..., 2)."""
    return points @ matrix[:, :2].T + matrix[:, 2]
