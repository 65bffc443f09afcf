"""Spawn points: evenly spaced along driving lanes outside junctions, kept away from junction mouths."""

from __future__ import annotations

import math

import numpy as np

from vlmrl.core.geometry import wrap_angle

SPAWN_SPACING_M = 20.0  # distance between consecutive spawn points on one lane
JUNCTION_MARGIN_M = 8.0  # no spawn point this close to a lane end that touches a junction (or a dead end)


def derive_spawn_points(
    lane_start: np.ndarray,
    points: np.ndarray,
    point_yaw: np.ndarray,
    point_s: np.ndarray,
    lane_length_m: np.ndarray,
    lane_junction: np.ndarray,
    successors: list[list[int]],
) -> dict[str, np.ndarray]:
    """Deterministic spawn poses (x, y, yaw_deg), their lanes and s, in lane order."""
    predecessors: list[list[int]] = [[] for _ in successors]
    for source, nexts in enumerate(successors):
        for j in nexts:
            predecessors[j].append(source)
    poses, lanes, ss = [], [], []
    for lane in np.flatnonzero(lane_junction < 0):
        length = float(lane_length_m[lane])
        lo = _margin(predecessors[lane], lane_junction)
        hi = length - _margin(successors[lane], lane_junction)
        if hi < lo:
            continue
        count = math.floor((hi - lo) / SPAWN_SPACING_M) + 1
        centre = (lo + hi) / 2
        for s in centre + (np.arange(count) - (count - 1) / 2) * SPAWN_SPACING_M:
            first, last = lane_start[lane], lane_start[lane + 1]
            lane_s = point_s[first:last]
            x = np.interp(s, lane_s, points[first:last, 0])
            y = np.interp(s, lane_s, points[first:last, 1])
            yaw = np.interp(s, lane_s, np.unwrap(point_yaw[first:last]))
            poses.append((x, y, math.degrees(float(wrap_angle(yaw)))))
            lanes.append(lane)
            ss.append(s)
    return {
        "spawn_points": np.array(poses, dtype=np.float64).reshape(-1, 3),
        "spawn_lane": np.array(lanes, dtype=np.int64),
        "spawn_s": np.array(ss, dtype=np.float64),
    }


def _margin(neighbours: list[int], lane_junction: np.ndarray) -> float:
    """A lane end needs a margin where it meets a junction or ends the road; not where it runs on."""
    if not neighbours or any(lane_junction[j] >= 0 for j in neighbours):
        return JUNCTION_MARGIN_M
    return 0.0
