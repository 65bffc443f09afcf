"""Oriented-box overlap between many vehicles at once (separating-axis test), vectorised over pairs.

Boxes are (centre xy, yaw, half extents). A bounding-circle pre-filter keeps the exact test to the few
pairs that are close; boxes that only touch (zero-area contact) do not overlap.
"""

from __future__ import annotations

import numpy as np


def boxes_overlap(
    xy_a: np.ndarray,
    yaw_a: np.ndarray,
    ext_a: np.ndarray,
    xy_b: np.ndarray,
    yaw_b: np.ndarray,
    ext_b: np.ndarray,
) -> np.ndarray:
    """Element-wise SAT: True where box a[k] and box b[k] overlap with positive area. Shapes (K,2)/(K,)."""
    ca, sa = np.cos(yaw_a), np.sin(yaw_a)
    cb, sb = np.cos(yaw_b), np.sin(yaw_b)
    dx = xy_b[:, 0] - xy_a[:, 0]
    dy = xy_b[:, 1] - xy_a[:, 1]
    # |cos| and |sin| of the relative yaw project one box's half extents onto the other's axes.
    cos_rel = np.abs(ca * cb + sa * sb)
    sin_rel = np.abs(sa * cb - ca * sb)
    la, wa = ext_a[:, 0], ext_a[:, 1]
    lb, wb = ext_b[:, 0], ext_b[:, 1]
    separated = np.abs(dx * ca + dy * sa) >= la + lb * cos_rel + wb * sin_rel
    separated |= np.abs(-dx * sa + dy * ca) >= wa + lb * sin_rel + wb * cos_rel
    separated |= np.abs(dx * cb + dy * sb) >= lb + la * cos_rel + wa * sin_rel
    separated |= np.abs(-dx * sb + dy * cb) >= wb + la * sin_rel + wa * cos_rel
    return ~separated


def overlapping_pairs(xy: np.ndarray, yaw: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """All pairs (i, j), i < j, of N boxes that overlap; int array (K, 2) in row-major order."""
    radius = np.hypot(extent[:, 0], extent[:, 1])
    diff = xy[:, None, :] - xy[None, :, :]
    dist2 = np.einsum("ijk,ijk->ij", diff, diff)
    reach = radius[:, None] + radius[None, :]
    close = np.triu(dist2 < reach * reach, k=1)
    i, j = np.nonzero(close)
    if i.size == 0:
        return np.empty((0, 2), dtype=np.int64)
    hit = boxes_overlap(xy[i], yaw[i], extent[i], xy[j], yaw[j], extent[j])
    return np.stack([i[hit], j[hit]], axis=1)
