"""Vehicle-state reward terms shared by the synthesis (Eq. 11) and the expert rewards, on DrivingState arrays.

Constants are the reference's (`reward_fn_5_default`): 3 m lateral offset, 90 degrees heading error,
0.4 m lateral-offset std. The angle factor uses the vehicle heading error, not the velocity direction
(the reference's velocity angle makes a standing car perfectly aligned).
"""

from __future__ import annotations

import numpy as np

from vlmrl.core.state import DrivingState, Termination

# Terminations that are failures: the reference's early stops, where reward_fn5 pays its -10 penalty.
FAILURES = (Termination.COLLISION, Termination.OFF_ROUTE, Termination.STALLED, Termination.TOO_FAST)


def failed(state: DrivingState) -> np.ndarray:
    """bool (N,): the episode terminated on this step by a failure (not by success, and not cut short: a
    truncated stall pays no penalty)."""
    ended = np.isin(np.atleast_1d(state.termination), np.asarray(FAILURES, dtype=np.int64))
    return ended & np.atleast_1d(np.asarray(state.terminal, dtype=bool))


def centering_factor(lateral_offset_m: np.ndarray, max_offset_m: float = 3.0) -> np.ndarray:
    """f_center = max(1 - |d|/max_offset, 0): 1 on the lane centre, 0 at max_offset and beyond."""
    return np.maximum(1.0 - np.abs(lateral_offset_m) / max_offset_m, 0.0)


def angle_factor(heading_error_rad: np.ndarray, max_angle_rad: float = np.pi / 2) -> np.ndarray:
    """f_angle = max(1 - |theta|/max_angle, 0) on the heading error to the lane."""
    return np.maximum(1.0 - np.abs(heading_error_rad) / max_angle_rad, 0.0)


def stability_factor(lateral_offset_std_m: np.ndarray, max_std_m: float = 0.4) -> np.ndarray:
    """f_stability = max(1 - std(last 30 lateral offsets)/max_std, 0)."""
    return np.maximum(1.0 - np.asarray(lateral_offset_std_m) / max_std_m, 0.0)


def speed_alignment(speed_kmh: np.ndarray, target_kmh: np.ndarray, v_max_kmh: float) -> np.ndarray:
    """r_speed = 1 - |v - v_target|/v_max (Eq. 11); below 0 only for v > v_target + v_max, as the reference."""
    return 1.0 - np.abs(np.asarray(speed_kmh) - target_kmh) / v_max_kmh


def band_speed_term(speed_kmh: np.ndarray, min_kmh: float, target_kmh: float, max_kmh: float) -> np.ndarray:
    """reward_fn5's speed term: v/min below min, 1 up to target, then linearly down to 0 at max (and below)."""
    v = np.asarray(speed_kmh, dtype=np.float64)
    return np.where(
        v < min_kmh,
        v / min_kmh,
        np.where(v <= target_kmh, 1.0, 1.0 - (v - target_kmh) / (max_kmh - target_kmh)),
    )


def speed_ms(state: DrivingState) -> np.ndarray:
    """|velocity| in m/s."""
    return np.asarray(state.speed_kmh, dtype=np.float64) / 3.6
