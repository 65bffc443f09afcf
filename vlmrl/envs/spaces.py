"""Observation and action spaces of the DrivingEnv, and how raw quantities are scaled into them.

`state` = (applied steer in [-1, 1], applied throttle minus applied brake in [-1, 1], speed / 10 m/s).
Speed is scaled (the reference feeds raw km/h, ~0..35, next to inputs in [-1, 1]): 25 km/h -> 0.69.
The pedal entry is signed so the policy sees its own braking too (the reference dropped the brake).
`waypoints` = the next 15 route waypoints in the ego frame, (forward, right) metres (CARLA's x, y).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

SPEED_SCALE_MS = 10.0
MAX_SCALED_SPEED = 10.0  # 100 m/s: beyond any vehicle's top speed
WAYPOINT_RANGE_M = 200.0


def action_space() -> spaces.Box:
    """(steer, throttle/brake) in [-1, 1]^2: steer -1 full left, +1 full right; pedal > 0 throttle, < 0 brake."""
    return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def observation_space(bev_shape: tuple[int, int, int], n_waypoints: int) -> spaces.Dict:
    """Dict(bev uint8 masks, state (steer, pedal, scaled speed), waypoints (n, 2) in the ego frame)."""
    return spaces.Dict(
        {
            "bev": spaces.Box(0, 255, shape=bev_shape, dtype=np.uint8),
            "state": spaces.Box(
                np.array([-1.0, -1.0, 0.0], np.float32),
                np.array([1.0, 1.0, MAX_SCALED_SPEED], np.float32),
                dtype=np.float32,
            ),
            "waypoints": spaces.Box(
                -WAYPOINT_RANGE_M, WAYPOINT_RANGE_M, shape=(n_waypoints, 2), dtype=np.float32
            ),
        }
    )


def state_vector(steer: float, throttle: float, brake: float, speed_ms: float) -> np.ndarray:
    """The `state` observation (see the module docstring), each entry clipped to its bounds."""
    pedal = min(max(throttle - brake, -1.0), 1.0)
    speed = min(max(speed_ms / SPEED_SCALE_MS, 0.0), MAX_SCALED_SPEED)
    return np.array([min(max(steer, -1.0), 1.0), pedal, speed], dtype=np.float32)


def waypoint_array(ego_frame_points: np.ndarray) -> np.ndarray:
    """Ego-frame route points (n, 2) as float32, clipped to the observation's range."""
    return np.clip(ego_frame_points, -WAYPOINT_RANGE_M, WAYPOINT_RANGE_M).astype(np.float32)
