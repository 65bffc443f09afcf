"""Poses between carla objects and ours. Our world frame is CARLA's (left-handed: x forward/east,
y right/south, z up, yaw from +x toward +y), so positions pass unchanged; yaw is radians in our arrays
and degrees in CARLA; our vehicle positions are bounding-box centres, CARLA's are actor origins."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vlmrl.carla.client import carla_module


def pose_of(transform: Any) -> tuple[float, float, float]:
    """(x m, y m, yaw rad) of a carla.Transform, the yaw wrapped to (-pi, pi]."""
    yaw = math.radians(transform.rotation.yaw)
    return float(transform.location.x), float(transform.location.y), math.atan2(math.sin(yaw), math.cos(yaw))


def transform_at(x: float, y: float, yaw_deg: float, z: float = 0.0) -> Any:
    """A carla.Transform at (x, y, z) m with yaw in degrees (pitch and roll 0)."""
    carla = carla_module()
    return carla.Transform(
        carla.Location(x=float(x), y=float(y), z=float(z)), carla.Rotation(yaw=float(yaw_deg))
    )


def box_centres(origin_xy: np.ndarray, yaw_rad: np.ndarray, box_offset_xy: np.ndarray) -> np.ndarray:
    """World xy of bounding-box centres, float64 (N,2) m, from actor origins (N,2) m, yaws (N,) rad and each
    box's offset in its actor's frame (N,2) m (carla.BoundingBox.location); pitch and roll taken as 0."""
    origin_xy = np.asarray(origin_xy, dtype=np.float64).reshape(-1, 2)
    yaw = np.asarray(yaw_rad, dtype=np.float64).reshape(-1)
    offset = np.asarray(box_offset_xy, dtype=np.float64).reshape(-1, 2)
    cos, sin = np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            origin_xy[:, 0] + cos * offset[:, 0] - sin * offset[:, 1],
            origin_xy[:, 1] + sin * offset[:, 0] + cos * offset[:, 1],
        ],
        axis=1,
    )


def origin_for_centre(
    x: float, y: float, yaw_deg: float, box_offset_xy: tuple[float, float]
) -> tuple[float, float]:
    """The actor origin (x, y) m that puts its bounding-box centre at (x, y) with the given yaw (degrees)."""
    yaw = math.radians(yaw_deg)
    ox, oy = box_offset_xy
    return x - (math.cos(yaw) * ox - math.sin(yaw) * oy), y - (math.sin(yaw) * ox + math.cos(yaw) * oy)


def planar(vector: Any) -> tuple[float, float]:
    """(x, y) of a carla.Vector3D (a velocity in m/s, a location in m)."""
    return float(vector.x), float(vector.y)


def speed_ms(velocity: Any) -> float:
    """|velocity| in m/s of a carla.Vector3D: the 3-D norm, as CARLA's and the reference's speeds are."""
    return math.sqrt(velocity.x * velocity.x + velocity.y * velocity.y + velocity.z * velocity.z)
