"""Collisions of the background vehicles with each other and with the ego.

Pairs are shortlisted before the step moves anyone (those that could touch after it), then only the
shortlist is tested for oriented-box overlap after the move.
"""

from __future__ import annotations

import numpy as np

from vlmrl.sim.collisions import boxes_overlap
from vlmrl.sim.traffic.fleet import Fleet, Roster
from vlmrl.sim.traffic.interface import Obstacle

CONTACT_SLACK_M = 3.0  # pairs this much beyond touching before a step cannot touch after it


def contact_candidates(fleet: Fleet, roster: Roster, ego: Obstacle | None) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (rows i, cols j > i; j = N is the ego) close enough before the step to touch after it.

    With an ego the roster must have been loaded this step.
    """
    if ego is None:
        xy, radius, valid = fleet.xy, fleet.radius(), fleet.active
    else:
        xy, radius = roster.xy, roster.radius
        valid = roster.valid.copy()
        valid[fleet.n] = True
    dx = xy[None, :, 0] - fleet.xy[:, None, 0]
    dy = xy[None, :, 1] - fleet.xy[:, None, 1]
    touch = radius[: fleet.n, None] + radius[None, :] + CONTACT_SLACK_M
    close = (dx * dx + dy * dy < touch * touch) & roster.upper[:, : len(xy)] & valid[None, :]
    close &= fleet.active[:, None]
    return close.nonzero()


def detect_collisions(
    fleet: Fleet,
    pairs: tuple[np.ndarray, np.ndarray],
    ego: Obstacle | None,
    time_s: float,
    crash_freeze_s: float,
) -> tuple[list[tuple[int, int]], list[int]]:
    """Overlapping boxes among the candidate pairs: (new background crash pairs, slots touching the ego).

    Vehicles that touch anything freeze until crash_freeze_s from now (then upkeep removes them); a pair
    is a new crash only if neither vehicle had crashed before.
    """
    crashes: list[tuple[int, int]] = []
    ego_contacts: list[int] = []
    rows, cols = pairs
    if rows.size == 0:
        return crashes, ego_contacts
    if ego is None:
        xy, yaw, ext = fleet.xy, fleet.yaw, fleet.extent
    else:
        xy = np.concatenate([fleet.xy, ego.xy[None]])
        yaw = np.append(fleet.yaw, ego.yaw_rad)
        ext = np.concatenate([fleet.extent, ego.extent[None]])
    reach = np.hypot(ext[rows, 0], ext[rows, 1]) + np.hypot(ext[cols, 0], ext[cols, 1])
    close = ((xy[rows] - xy[cols]) ** 2).sum(axis=1) < reach * reach
    if not close.any():
        return crashes, ego_contacts
    rows, cols = rows[close], cols[close]
    hit = boxes_overlap(xy[rows], yaw[rows], ext[rows], xy[cols], yaw[cols], ext[cols])
    n = fleet.n
    for i, j in zip(rows[hit].tolist(), cols[hit].tolist(), strict=True):
        if not fleet.active[i] or (j < n and not fleet.active[j]):
            continue
        if j == n:
            ego_contacts.append(i)
        elif fleet.crashed_until[i] == np.inf and fleet.crashed_until[j] == np.inf:
            crashes.append((i, j))
        for k in (i, j) if j < n else (i,):
            if fleet.crashed_until[k] == np.inf:
                fleet.crashed_until[k] = time_s + crash_freeze_s
    return crashes, ego_contacts
