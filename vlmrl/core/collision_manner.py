"""The manner of a vehicle collision, from the world's snapshot at the first contact.

The classes follow the manner-of-collision classes of crash reports (NHTSA's MMUCC: front-to-rear,
front-to-front, angle, sideswipe), told from the ego's side: "rear_end" is the ego running into the back
of the car ahead, "rear_ended" a car running into the ego's back. The env reports it in
`info["collision_manner"]`; training and evaluation records count it (docs/metrics.md).
"""

from __future__ import annotations

import numpy as np

from vlmrl.core.geometry import to_ego_frame, wrap_angle
from vlmrl.core.state import CollisionKind
from vlmrl.core.world import WorldSnapshot

COLLISION_MANNERS = ("rear_end", "rear_ended", "sideswipe", "head_on", "angle", "unknown")
SAME_DIRECTION_RAD = float(np.deg2rad(30.0))  # headings this close (or this close to opposite) run along
STANDING_MS = 0.3  # the car hit was standing below this speed (about 1 km/h)
Manner = tuple[str, bool | None]  # (a COLLISION_MANNERS name, whether the car hit stood; None: unknown)


def collision_manner(snapshot: WorldSnapshot) -> Manner | None:
    """(manner, whether the car hit stood) of the step's first vehicle contact; None without one.
    "unknown" (and None) when the partner is not among the snapshot's vehicles."""
    partners = [e.other_id for e in snapshot.collisions if e.other_kind == CollisionKind.VEHICLE]
    if not partners:
        return None
    found = np.flatnonzero(np.asarray(snapshot.actor_ids) == partners[0])
    if not len(found):
        return "unknown", None
    i = int(found[0])
    xy = np.asarray(snapshot.actor_xy, np.float64)[i : i + 1]
    ahead_m, side_m = to_ego_frame(xy, np.asarray(snapshot.ego_xy, np.float64), snapshot.ego_yaw_rad)[0]
    heading_rad = abs(float(wrap_angle(float(snapshot.actor_yaw_rad[i]) - snapshot.ego_yaw_rad)))
    standing = bool(float(snapshot.actor_speed_ms[i]) < STANDING_MS)
    if SAME_DIRECTION_RAD <= heading_rad <= np.pi - SAME_DIRECTION_RAD:
        return "angle", standing
    if abs(side_m) >= abs(ahead_m):
        return "sideswipe", standing
    if heading_rad > np.pi - SAME_DIRECTION_RAD:
        return "head_on", standing
    return ("rear_end" if ahead_m > 0 else "rear_ended"), standing
