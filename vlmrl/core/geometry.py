"""Plane geometry shared by the world, the env, the renderer and the autopilot, in CARLA's frame.

World frame = CARLA's (x forward/east, y right/south, yaw from +x toward +y), angles in radians.
"""

from __future__ import annotations

from typing import overload

import numpy as np


@overload
def wrap_angle(angle: float) -> float: ...


@overload
def wrap_angle(angle: np.ndarray) -> np.ndarray: ...


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians to (-pi, pi] (elementwise for arrays)."""
    return np.pi - np.mod(np.pi - angle, 2 * np.pi)


def to_ego_frame(points: np.ndarray, ego_xy: np.ndarray, ego_yaw_rad: float) -> np.ndarray:
    """World points (N,2) -> ego frame (forward, right) metres."""
    c, s = np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)
    rel = points - ego_xy[None, :]
    return np.stack([rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c], axis=1)


def box_corners(xy: np.ndarray, yaw_rad: np.ndarray | float, extent: np.ndarray) -> np.ndarray:
    """World corners (N, 4, 2) of oriented boxes: centres (N,2), yaw (N,), half length/width (N,2)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
    extent = np.asarray(extent, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    signs = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])  # front-left, front-right, ...
    local = signs[None, :, :] * extent[:, None, :]  # (N,4,2) in (forward, right)
    fx, ry = local[..., 0], local[..., 1]
    return np.stack([xy[:, None, 0] + fx * c - ry * s, xy[:, None, 1] + fx * s + ry * c], axis=-1)
