"""The World contract: what DrivingEnv drives, and the typed values a world returns on every step.

The embedded simulator (`vlmrl.sim`) and a CARLA server adapter implement `World`; everything above the
world (routes, observations, rewards, training, evaluation) sees only these types. Frame = CARLA's
(x forward/east, y right/south, yaw from +x toward +y).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from vlmrl.core.graph import LaneGraph

EGO_ID = 0


class SignalState(enum.IntEnum):
    """A traffic light's state, with carla.TrafficLightState's codes."""

    RED = 0
    YELLOW = 1
    GREEN = 2
    OFF = 3
    UNKNOWN = 4


def _no_rows(*trailing: int) -> np.ndarray:
    return np.zeros((0, *trailing), dtype=np.float64)


@dataclass(frozen=True)
class EgoParams:
    """Physical limits of the ego car (defaults: a mid-size sedan, CARLA's Tesla Model 3 footprint)."""

    wheelbase_m: float = 2.875
    max_steer_deg: float = 35.0  # road-wheel angle at full lock
    half_length_m: float = 2.396
    half_width_m: float = 1.082
    max_accel_ms2: float = 4.0  # full throttle at standstill; falls linearly to 0 at top speed
    top_speed_ms: float = 50.0
    max_brake_ms2: float = 8.0  # full brake
    rolling_decel_ms2: float = 0.3  # rolling resistance + engine braking while moving
    drag_per_ms2: float = 5e-4  # aerodynamic deceleration = drag_per_ms2 * v^2

    @property
    def centre_offset_m(self) -> float:
        """Distance from the rear axle forward to the box centre (the centre sits mid-wheelbase)."""
        return 0.5 * self.wheelbase_m

    @property
    def min_turn_radius_m(self) -> float:
        """Radius of the rear axle's circle at full lock."""
        return self.wheelbase_m / math.tan(math.radians(self.max_steer_deg))


@dataclass
class VehicleControl:
    """A control like carla.VehicleControl: steer in [-1, 1], throttle and brake in [0, 1]."""

    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0

    def applied_after(self, previous: VehicleControl, steer_smoothing: float) -> VehicleControl:
        """What a world applies for this request: values clipped to their ranges and the steering through
        the first-order filter `steer_smoothing` from `previous` (ValueError for a non-finite value)."""
        values = (self.steer, self.throttle, self.brake)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"control must be finite, got {self}")
        steer = min(1.0, max(-1.0, float(self.steer)))
        return VehicleControl(
            steer_smoothing * previous.steer + (1.0 - steer_smoothing) * steer,
            min(1.0, max(0.0, float(self.throttle))),
            min(1.0, max(0.0, float(self.brake))),
        )


@dataclass
class CollisionEvent:
    """One contact of the ego on this step."""

    actor_id: int  # the ego's (EGO_ID) or a vehicle's id
    other_id: int  # partner vehicle id, -1 for static / off-road
    other_kind: int  # CollisionKind
    speed_kmh: float  # the actor's speed at impact


@dataclass
class WorldSnapshot:
    """Everything the env needs after one step (arrays are copies the caller may keep)."""

    time_s: float
    frame: int
    ego_xy: np.ndarray  # (2,) box centre
    ego_yaw_rad: float
    ego_speed_ms: float
    ego_velocity: np.ndarray  # (2,)
    ego_control: VehicleControl  # applied (smoothed) control
    ego_extent: np.ndarray  # (2,) half length, half width
    actor_ids: np.ndarray  # (A,) background vehicles present now
    actor_xy: np.ndarray  # (A,2)
    actor_yaw_rad: np.ndarray  # (A,)
    actor_speed_ms: np.ndarray  # (A,)
    actor_extent: np.ndarray  # (A,2)
    collisions: list[CollisionEvent]
    off_road: bool
    signals: np.ndarray  # (S,) int64 SignalState of each light, in LaneGraph.signals order
    walker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (W,) walkers now
    walker_xy: np.ndarray = field(default_factory=lambda: _no_rows(2))  # (W,2) m
    walker_yaw_rad: np.ndarray = field(default_factory=lambda: _no_rows())  # (W,) heading of motion
    walker_speed_ms: np.ndarray = field(default_factory=lambda: _no_rows())  # (W,)
    walker_extent: np.ndarray = field(default_factory=lambda: _no_rows(2))  # (W,2) half length, half width
    has_ego: bool = True  # False until spawn_ego (benchmarks run traffic only)
    ego_id: int = EGO_ID


class World(Protocol):
    """What DrivingEnv needs from a world: the embedded simulator or a CARLA server adapter."""

    graph: LaneGraph
    dt: float  # simulated seconds per step
    ego_params: EgoParams  # the ego car's physical parameters
    steer_smoothing: float  # the world's first-order steering filter (0: none)

    def reset(self, seed: int | None) -> None:
        """Re-seed and respawn the background traffic; the ego is removed until spawn_ego."""

    def spawn_ego(self, x: float, y: float, yaw_deg: float) -> WorldSnapshot:
        """Place (or teleport) the ego at rest with its box centre at (x, y), yaw in degrees."""

    def set_traffic(self, n_vehicles: int) -> None:
        """Replace the background traffic by n_vehicles new vehicles."""

    def set_pedestrians(self, n_walkers: int) -> None:
        """Replace the walkers by n_walkers new ones on the sidewalks (0: none, the default)."""

    def step(self, control: VehicleControl | None) -> WorldSnapshot:
        """Advance one dt under the control (None: no control); the snapshot after the step."""

    def close(self) -> None:
        """Release what the world holds (a server connection, spawned actors)."""
