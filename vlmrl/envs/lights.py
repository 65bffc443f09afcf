"""Red-light infractions of the ego: which lights it ran on a step, each light counted once per episode.

A light governs entering the junction connectors `graph.signal_lanes` lists; its stop line lies across
each such lane's start (s = 0). The ego runs a red light when a point 0.8 half lengths behind its centre
(its tail, as CARLA-Roach's RunRedLight criterion takes it) crosses that line forward, within the lane's
width and heading within 60 degrees of the lane's, while the light is red. Yellow is not an infraction
(nor in CARLA's criteria).
"""

from __future__ import annotations

import numpy as np

from vlmrl.core.graph import LaneGraph
from vlmrl.core.world import SignalState

TAIL_FRACTION = 0.8  # the tail point sits this many half lengths behind the box centre
MIN_ALIGNMENT = 0.5  # cos(60 deg): a car crossing the line at a steeper angle is not entering that lane
MAX_STEP_M = 5.0  # a larger jump along a lane in one step is a teleport (a respawn), never a crossing


class RedLightMonitor:
    """Tracks the ego's tail against every stop line of one map and counts the red lights it runs."""

    def __init__(self, graph: LaneGraph) -> None:
        first = graph.lane_start[graph.signal_lanes[:, 1]]
        yaw = graph.point_yaw[first]
        self._signal = np.asarray(graph.signal_lanes[:, 0], dtype=np.int64)  # (Q,) light of each stop line
        self._start = np.asarray(graph.points[first], dtype=np.float64)  # (Q,2) m, the lane's s = 0
        self._forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)  # (Q,2) unit, the lane's heading
        self._right = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)  # (Q,2) unit
        self._half_width = np.asarray(graph.point_width[first], dtype=np.float64) / 2.0  # (Q,) m
        self._along = np.zeros(len(first))  # (Q,) m, the tail's signed distance past each line
        self.counted: set[int] = set()  # lights run in this episode

    def reset(self, ego_xy: np.ndarray, ego_yaw_rad: float, half_length_m: float) -> None:
        """A new episode from this pose: nothing run yet."""
        self.counted = set()
        self._along = self._tail_along(ego_xy, ego_yaw_rad, half_length_m)[0]

    def update(
        self, ego_xy: np.ndarray, ego_yaw_rad: float, half_length_m: float, signals: np.ndarray
    ) -> list[int]:
        """The lights (signal indices, ascending) first run on this step, given the lights' states now."""
        along, across = self._tail_along(ego_xy, ego_yaw_rad, half_length_m)
        crossed = (self._along < 0.0) & (along >= 0.0) & (along - self._along < MAX_STEP_M)
        self._along = along
        if not crossed.any():
            return []
        aligned = self._forward @ np.array([np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)]) > MIN_ALIGNMENT
        hits = crossed & aligned & (np.abs(across) <= self._half_width)
        if not hits.any():
            return []
        red = np.asarray(signals, dtype=np.int64)[self._signal[hits]] == SignalState.RED
        new = sorted(set(self._signal[hits][red].tolist()) - self.counted)
        self.counted.update(new)
        return new

    def _tail_along(
        self, ego_xy: np.ndarray, ego_yaw_rad: float, half_length_m: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(along, across) (Q,) m: the tail point relative to each stop line, along and across its lane."""
        heading = np.array([np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)])
        tail = np.asarray(ego_xy, dtype=np.float64) - TAIL_FRACTION * half_length_m * heading
        offset = tail[None, :] - self._start
        return np.einsum("qd,qd->q", offset, self._forward), np.einsum("qd,qd->q", offset, self._right)
