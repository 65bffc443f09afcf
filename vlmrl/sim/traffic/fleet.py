"""The background vehicles' state: one array per quantity, indexed by slot (first axis, N slots).

Every slot array is declared once, as a field of Fleet with its dtype, trailing shape and the value an
empty slot holds; allocation, growth and emptying a slot are all derived from these declarations, so a
new array cannot be forgotten by one of them. Roster adds the ego as entry N for the searches that treat
it as one more vehicle.
"""

from __future__ import annotations

import math
from dataclasses import Field, dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vlmrl.sim.traffic.interface import Obstacle

# Half extents (length, width) of CARLA's Tesla Model 3, Audi TT and Chevrolet Impala: the reference's fleet.
FLEET_EXTENTS = np.array([[2.396, 1.082], [2.090, 0.997], [2.680, 1.010]])
PATH_LANES = 12  # lanes kept ahead in each vehicle's path
GROUP_LANES = 4  # lanes of one junction crossing (connectors chained through short gaps)
HOLDS = 2  # junction crossings one vehicle may hold at once
PARKED_XY = 1e7  # where empty slots sit, far from everything (each slot 10 m from the previous one)


def _slot(dtype: type, fill: object, shape: tuple[int, ...] = (), *, keep: bool = False):
    """Declare a slot array: dtype, shape after the slot axis and the value of an empty slot, which a
    vehicle leaving restores unless `keep` (then the next vehicle placed in the slot overwrites it)."""
    return field(metadata={"dtype": dtype, "fill": fill, "shape": shape, "keep": keep})


@dataclass(eq=False)
class Fleet:
    """Per-slot arrays of the background vehicles (P = PATH_LANES, G = GROUP_LANES, H = HOLDS).

    Distances along a path (s, path_*, next_*, held_*) are measured from the start of the lane being
    driven (path[:, 0]) and shift by its length when the vehicle passes onto the next lane. Times
    (crashed_until, arrival, granted_at) are sim times in s; inf = not crashed / not waiting / never.
    """

    active: np.ndarray = _slot(bool, False)  # (N,) the slot holds a vehicle
    ids: np.ndarray = _slot(np.int64, -1)  # (N,) vehicle id, unique per Traffic; -1 = empty slot
    path: np.ndarray = _slot(np.int64, 0, (PATH_LANES,), keep=True)  # (N,P) lanes ahead, [:, 0] = current
    path_end: np.ndarray = _slot(np.float64, np.inf, (PATH_LANES,), keep=True)  # (N,P) m; inf: dead end
    path_start: np.ndarray = _slot(np.float64, np.inf, (PATH_LANES,), keep=True)  # (N,P) m
    path_count: np.ndarray = _slot(np.int64, 0, keep=True)  # (N,) lanes in the path before a dead end
    s: np.ndarray = _slot(np.float64, 0.0, keep=True)  # (N,) m, box centre along path[:, 0]
    speed: np.ndarray = _slot(np.float64, 0.0)  # (N,) m/s
    desired: np.ndarray = _slot(np.float64, 1.0, keep=True)  # (N,) m/s, speed on a free road
    extent: np.ndarray = _slot(np.float64, FLEET_EXTENTS[0], (2,), keep=True)  # (N,2) m, half length, width
    xy: np.ndarray = _slot(np.float64, PARKED_XY, (2,), keep=True)  # (N,2) m, box centre (clear parks it)
    yaw: np.ndarray = _slot(np.float64, 0.0, keep=True)  # (N,) rad, from +x toward +y
    stopped_s: np.ndarray = _slot(np.float64, 0.0)  # (N,) s standing still without a break
    crashed_until: np.ndarray = _slot(np.float64, np.inf)  # (N,) s, when a crashed vehicle leaves
    arrival: np.ndarray = _slot(np.float64, np.inf)  # (N,) s, since when it heads its junction's queue
    next_group: np.ndarray = _slot(np.int64, -1, (GROUP_LANES,))  # (N,G) next crossing not held, -1 padded
    next_start: np.ndarray = _slot(np.float64, np.inf)  # (N,) m, where that crossing starts
    next_end: np.ndarray = _slot(np.float64, np.inf)  # (N,) m, where it ends
    held: np.ndarray = _slot(np.int64, -1, (HOLDS, GROUP_LANES))  # (N,H,G) granted crossings, nearer first
    held_start: np.ndarray = _slot(np.float64, -np.inf, (HOLDS,))  # (N,H) m
    held_end: np.ndarray = _slot(np.float64, -np.inf, (HOLDS,))  # (N,H) m
    granted_at: np.ndarray = _slot(np.float64, np.inf, keep=True)  # (N,) s, time of its latest grant
    n: int = field(init=False)  # number of slots (occupied or not)

    def __post_init__(self) -> None:
        self.n = len(self.active)

    @classmethod
    def empty(cls, n: int) -> Fleet:
        """n empty slots: every array at its declared fill."""
        return cls(**{f.name: _filled(f, n) for f in SLOT_FIELDS})

    def grown(self, k: int) -> Fleet:
        """A fleet with k more empty slots at the end, every vehicle kept in its slot."""
        bigger = Fleet.empty(self.n + k)
        for f in SLOT_FIELDS:
            getattr(bigger, f.name)[: self.n] = getattr(self, f.name)
        return bigger

    def clear(self, slot: int) -> None:
        """Empty a slot (its vehicle leaves the world): arrays not kept back to their fill, the box parked."""
        for name, fill in _CLEARED:
            getattr(self, name)[slot] = fill
        self.xy[slot] = PARKED_XY + 10.0 * slot

    def radius(self) -> np.ndarray:
        """Half diagonal of each box (N,), m: no two boxes farther apart than their radii touch."""
        return np.hypot(self.extent[:, 0], self.extent[:, 1])


def _filled(f: Field, n: int) -> np.ndarray:
    """The declared slot array for n slots, all at the declared fill."""
    return np.full((n, *f.metadata["shape"]), f.metadata["fill"], f.metadata["dtype"])


SLOT_FIELDS = tuple(f for f in fields(Fleet) if "dtype" in f.metadata)  # the slot arrays
_CLEARED = tuple((f.name, f.metadata["fill"]) for f in SLOT_FIELDS if not f.metadata["keep"])


class Roster:
    """The vehicles plus the ego as entry N, for the searches that treat the ego as one more vehicle.

    The buffers are kept from step to step and refilled by load (cheaper than appending the ego to each
    array every step); they also hold index constants of this fleet size.
    """

    def __init__(self, n: int) -> None:
        self.lane = np.zeros(n + 1, dtype=np.int64)  # int64 (N+1,) lane driven (the ego's: 0 when off lanes)
        self.s = np.zeros(n + 1)  # float64 (N+1,) m along that lane
        self.half = np.zeros(n + 1)  # float64 (N+1,) m, half length
        self.speed = np.zeros(n + 1)  # float64 (N+1,) m/s
        self.valid = np.zeros(n + 1, dtype=bool)  # bool (N+1,) a vehicle, or the ego driving along a lane
        self.xy = np.zeros((n + 1, 2))  # float64 (N+1,2) m, box centre
        self.radius = np.zeros(n + 1)  # float64 (N+1,) m, half diagonal
        self.upper = np.triu(np.ones((n, n + 1), dtype=bool), k=1)  # bool (N,N+1) pairs (i, j > i)
        self.rows = np.arange(n)[:, None]  # int64 (N,1) slot numbers, for row-wise indexing

    def load(self, fleet: Fleet, ego: Obstacle) -> None:
        """Copy the vehicles and the ego (entry N) into the buffers."""
        n = fleet.n
        self.lane[:n] = fleet.path[:, 0]
        self.lane[n] = max(ego.lane, 0)
        self.s[:n] = fleet.s
        self.s[n] = ego.s
        self.half[:n] = fleet.extent[:, 0]
        self.half[n] = ego.extent[0]
        self.speed[:n] = fleet.speed
        self.speed[n] = ego.speed_ms
        self.valid[:n] = fleet.active
        self.valid[n] = ego.lane >= 0  # in the lane search only while it drives along a lane
        self.xy[:n] = fleet.xy
        self.xy[n] = ego.xy
        self.radius[:n] = fleet.radius()
        self.radius[n] = math.hypot(ego.extent[0], ego.extent[1])
