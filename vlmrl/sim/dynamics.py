"""Ego vehicle dynamics: a kinematic bicycle about the rear axle with pedal, brake, drag and steering limits.

The state is integrated exactly along the arc the rear axle follows during one step, so a held steering
angle traces a circle of radius wheelbase / tan(road-wheel angle) with no numerical drift.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vlmrl.core.geometry import wrap_angle
from vlmrl.core.world import EgoParams


@dataclass
class EgoState:
    """Rear-axle pose (CARLA frame, yaw in radians) and forward speed (never negative)."""

    rear_x: float
    rear_y: float
    yaw_rad: float
    speed_ms: float


def longitudinal_accel(speed_ms: float, throttle: float, brake: float, params: EgoParams) -> float:
    """Acceleration from pedals, drag and rolling resistance (m/s^2); resistances vanish at standstill."""
    drive = throttle * params.max_accel_ms2 * max(0.0, 1.0 - speed_ms / params.top_speed_ms)
    resist = (params.rolling_decel_ms2 + params.drag_per_ms2 * speed_ms * speed_ms) if speed_ms > 0.0 else 0.0
    return drive - brake * params.max_brake_ms2 - resist


def step_bicycle(
    state: EgoState, steer: float, throttle: float, brake: float, params: EgoParams, dt: float
) -> None:
    """Advance `state` in place by dt under an applied control (steer in [-1, 1], pedals in [0, 1])."""
    accel = longitudinal_accel(state.speed_ms, throttle, brake, params)
    new_speed = max(0.0, state.speed_ms + accel * dt)
    distance = 0.5 * (state.speed_ms + new_speed) * dt
    curvature = math.tan(steer * math.radians(params.max_steer_deg)) / params.wheelbase_m
    turn = distance * curvature
    half = 0.5 * turn
    chord = distance * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
    heading = state.yaw_rad + half
    state.rear_x += chord * math.cos(heading)
    state.rear_y += chord * math.sin(heading)
    state.yaw_rad = float(wrap_angle(state.yaw_rad + turn))
    state.speed_ms = new_speed
