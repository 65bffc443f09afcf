"""Intelligent Driver Model (Treiber et al. 2000): car-following acceleration, vectorised over vehicles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IdmParams:
    """IDM constants for urban traffic."""

    max_accel_ms2: float = 1.8  # a
    comfort_decel_ms2: float = 2.5  # b
    max_decel_ms2: float = 8.0  # physical braking limit the output is clipped to
    time_headway_s: float = 1.2  # T
    jam_gap_m: float = 2.0  # s0
    exponent: float = 4.0  # delta


def idm_accel(
    speed: np.ndarray,
    desired_speed: np.ndarray,
    gap: np.ndarray,
    closing_speed: np.ndarray,
    params: IdmParams,
) -> np.ndarray:
    """Acceleration for each vehicle given the bumper gap to its leader (inf if none) and v - v_leader; a
    vehicle whose desired speed is 0 brakes and, once stopped, stays stopped (IDM alone would creep)."""
    free = 1.0 - (speed / np.maximum(desired_speed, 1e-3)) ** params.exponent
    root = 2.0 * np.sqrt(params.max_accel_ms2 * params.comfort_decel_ms2)
    desired_gap = params.jam_gap_m + np.maximum(
        0.0, speed * params.time_headway_s + speed * closing_speed / root
    )
    interaction = (desired_gap / np.maximum(gap, 0.1)) ** 2
    accel = params.max_accel_ms2 * (free - interaction)
    accel = np.where(desired_speed > 0.0, accel, np.minimum(accel, 0.0))
    return np.clip(accel, -params.max_decel_ms2, params.max_accel_ms2)
