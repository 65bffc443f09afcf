"""DrivingState: every vehicle-state quantity the rewards and metrics need, as arrays.

One step of one env is a state whose fields are 0-d arrays; a batch (for the labeller or a test)
stacks N of them into 1-d arrays of length N. Rewards are pure functions of these fields.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import numpy as np


class CollisionKind(enum.IntEnum):
    """What the ego hit; `NONE` when it hit nothing."""

    NONE = 0
    VEHICLE = 1
    STATIC = 2  # kerb, off-road obstacle, anything that is neither a vehicle nor a walker
    PEDESTRIAN = 3  # a walker


class Termination(enum.IntEnum):
    """Why an episode ended on this step; `NONE` while it goes on."""

    NONE = 0
    COLLISION = 1
    OFF_ROUTE = 2  # more than max_lateral_offset_m from the lane centre (training)
    STALLED = 3  # slower than 1 km/h for 90 s
    TOO_FAST = 4  # above the optional max speed (training)
    ROUTE_END = 5  # evaluation: the route's final waypoint was reached (or passed)
    DISTANCE = 6  # training: the distance budget (3,000 m) was driven
    TIME_LIMIT = 7  # truncation by an outer time limit
    RED_LIGHT = 8  # entered a junction against a red light (env.traffic_lights: obey)


@dataclass
class DrivingState:
    """Vehicle state after one step (fields 0-d) or a batch of steps (fields shape (N,))."""

    speed_kmh: np.ndarray  # |velocity| in km/h
    longitudinal_speed_ms: np.ndarray  # velocity along the lane/route heading, m/s (ChatScene's v_lon)
    lateral_offset_m: np.ndarray  # signed distance from the route's lane centre, + = right of centre
    lateral_offset_std_m: np.ndarray  # std of the last 30 lateral offsets (reset on a new route)
    heading_error_rad: np.ndarray  # vehicle heading minus lane heading, wrapped to (-pi, pi]
    steer: np.ndarray  # applied (smoothed) steer in [-1, 1]
    throttle: np.ndarray  # applied throttle in [0, 1]
    brake: np.ndarray  # applied brake in [0, 1]
    steer_std_episode: np.ndarray  # std of the applied steer over the episode so far (Revolve)
    front_distance_m: np.ndarray  # free distance ahead along the heading, capped at 20 m (Revolve-auto)
    collided: np.ndarray  # bool: a collision happened on this step
    collision_kind: np.ndarray  # int CollisionKind
    collision_speed_kmh: np.ndarray  # ego speed at impact (0 without a collision)
    distance_step_m: np.ndarray  # metres driven on this step (never a teleport)
    distance_driven_m: np.ndarray  # metres driven in the episode so far
    route_progress: np.ndarray  # fraction of the current route done, in [0, 1]
    routes_completed: np.ndarray  # routes finished in this episode plus the current route's progress
    success: np.ndarray  # bool: the final waypoint was reached within 5 m
    terminal: np.ndarray  # bool: the episode ended on this step (terminated, not truncated)
    termination: np.ndarray  # int Termination

    @classmethod
    def stack(cls, states: list[DrivingState]) -> DrivingState:
        """Stack single-step states (or batches) into one batch along axis 0."""
        return cls(
            **{
                f.name: np.concatenate([np.atleast_1d(getattr(s, f.name)) for s in states])
                for f in fields(cls)
            }
        )

    @classmethod
    def zeros(cls, n: int) -> DrivingState:
        """A batch of n all-zero states (ints/bools as their zero); a base for tests and padding."""
        kinds = {
            "collided": bool,
            "success": bool,
            "terminal": bool,
            "collision_kind": np.int64,
            "termination": np.int64,
        }
        return cls(**{f.name: np.zeros(n, dtype=kinds.get(f.name, np.float64)) for f in fields(cls)})

    def __len__(self) -> int:
        return int(np.atleast_1d(self.speed_kmh).shape[0])
