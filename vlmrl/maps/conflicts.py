"""Conflict pairs between junction connectors: two paths through one junction that cross or merge."""

from __future__ import annotations

import numpy as np

SAME_POINT_M = 0.5  # lane ends closer than this are the same point (a merge, a shared entry)


def junction_conflicts(
    lane_start: np.ndarray, points: np.ndarray, lane_junction: np.ndarray, successors: list[list[int]]
) -> np.ndarray:
    """(K,2) int64 pairs i<j of connectors of the same junction that merge (same end, different starts)
    or whose polylines cross. Connectors leaving from the same point only diverge and do not conflict."""
    pairs = []
    for junction in np.unique(lane_junction[lane_junction >= 0]):
        connectors = np.flatnonzero(lane_junction == junction)
        polylines = [points[lane_start[i] : lane_start[i + 1]] for i in connectors]
        for a in range(len(connectors)):
            for b in range(a + 1, len(connectors)):
                i, j = int(connectors[a]), int(connectors[b])
                if _conflict(polylines[a], polylines[b], j in successors[i] or i in successors[j]):
                    pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _conflict(p: np.ndarray, q: np.ndarray, chained: bool) -> bool:
    same_start = np.linalg.norm(p[0] - q[0]) < SAME_POINT_M
    same_end = np.linalg.norm(p[-1] - q[-1]) < SAME_POINT_M
    if same_start or chained:
        return False
    if same_end:
        return True
    if np.any(p.min(axis=0) > q.max(axis=0)) or np.any(q.min(axis=0) > p.max(axis=0)):
        return False
    return polylines_cross(p, q)


def polylines_cross(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether any segment of polyline p properly intersects any segment of polyline q."""
    a0, a1 = p[:-1, None, :], p[1:, None, :]
    b0, b1 = q[None, :-1, :], q[None, 1:, :]

    def orient(o, u, v):
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (
            v[..., 0] - o[..., 0]
        )

    d1, d2 = orient(a0, a1, b0), orient(a0, a1, b1)
    d3, d4 = orient(b0, b1, a0), orient(b0, b1, a1)
    return bool(np.any((d1 * d2 < 0) & (d3 * d4 < 0)))
