"""Each vehicle's path: a FIFO of PATH_LANES lanes, extended with random successors as it is consumed.

Also what is read off a path: the next junction crossing on it, the curve speed ahead and centre-line
samples ahead (for the geometric leader search).
"""

from __future__ import annotations

import numpy as np

from vlmrl.sim.lanes import ADVISORY_DECEL_MS2, LaneTable
from vlmrl.sim.traffic.fleet import GROUP_LANES, PATH_LANES, Fleet

GROUP_GAP_M = 8.0  # connectors separated by a shorter ordinary lane are reserved as one crossing
SAMPLE_STEP_M = 2.0  # below the smallest inflated box length (about 4.6 m), so no box is stepped over
N_SAMPLES = 15
SAMPLE_OFFSETS_M = np.arange(N_SAMPLES) * SAMPLE_STEP_M  # distances of the samples ahead of the centre
LOOKAHEAD_M = SAMPLE_STEP_M * (N_SAMPLES - 1)
ROW_SPAN_M = 1e7  # per-row offset that makes one searchsorted serve all paths


def set_route(fleet: Fleet, table: LaneTable, slot: int, route: list[int], rng: np.random.Generator) -> None:
    """Start the slot's path with the given lanes (at most PATH_LANES), then extend it at random."""
    route = route[:PATH_LANES]
    fleet.path[slot] = route[-1]
    fleet.path[slot, : len(route)] = route
    fleet.path_end[slot] = np.inf
    fleet.path_end[slot, : len(route)] = np.cumsum(table.length[route])
    fleet.path_count[slot] = len(route)
    extend(fleet, table, slot, rng)


def extend(fleet: Fleet, table: LaneTable, slot: int, rng: np.random.Generator) -> None:
    """Fill the path FIFO with random successors; past a dead end the last lane repeats (end = inf)."""
    count = fleet.path_count[slot]
    while count < PATH_LANES:
        options = table.live_successors[fleet.path[slot, count - 1]]
        if not options:
            fleet.path[slot, count:] = fleet.path[slot, count - 1]
            break
        lane = options[int(rng.integers(len(options)))] if len(options) > 1 else options[0]
        fleet.path[slot, count] = lane
        fleet.path_end[slot, count] = fleet.path_end[slot, count - 1] + table.length[lane]
        count += 1
    fleet.path_count[slot] = count
    fleet.path_start[slot] = fleet.path_end[slot] - table.length[fleet.path[slot]]


def advance(fleet: Fleet, table: LaneTable, slot: int, rng: np.random.Generator) -> bool:
    """Move a vehicle whose centre passed its lane's end onto the next lane; False at a dead end."""
    if fleet.path_count[slot] < 2:
        return False
    shift = table.length[fleet.path[slot, 0]]
    fleet.path[slot, :-1] = fleet.path[slot, 1:]
    fleet.path_end[slot, :-1] = fleet.path_end[slot, 1:] - shift
    fleet.path_end[slot, -1] = np.inf
    fleet.path_count[slot] -= 1
    fleet.s[slot] -= shift
    fleet.next_start[slot] -= shift
    fleet.next_end[slot] -= shift
    fleet.held_start[slot] -= shift
    fleet.held_end[slot] -= shift
    extend(fleet, table, slot, rng)
    if fleet.next_group[slot, 0] < 0:
        find_next_crossing(fleet, table, slot)
    return True


def find_next_crossing(fleet: Fleet, table: LaneTable, slot: int) -> None:
    """Set the next junction crossing on the path that the vehicle does not hold yet (next_group, next_*):
    its first connector and those chained to it through ordinary lanes shorter than GROUP_GAP_M."""
    fleet.next_group[slot] = -1
    fleet.next_start[slot] = np.inf
    fleet.next_end[slot] = np.inf
    path, ends = fleet.path[slot], fleet.path_end[slot]
    count = int(fleet.path_count[slot])
    connector = table.is_connector
    held = set(fleet.held[slot].ravel().tolist())
    k = 1
    while k < count and (not connector[path[k]] or int(path[k]) in held):
        k += 1
    if k >= count:
        return
    group = [int(path[k])]
    last = k
    j = k + 1
    while j < count and len(group) < GROUP_LANES:
        if connector[path[j]]:
            group.append(int(path[j]))
            last = j
        elif not (table.length[path[j]] < GROUP_GAP_M and j + 1 < count and connector[path[j + 1]]):
            break
        j += 1
    fleet.next_group[slot, : len(group)] = group
    fleet.next_start[slot] = ends[k] - table.length[path[k]]
    fleet.next_end[slot] = ends[last]


def curve_speed(fleet: Fleet, table: LaneTable) -> np.ndarray:
    """Speed (N,) m/s from which each vehicle can still slow down comfortably for the curves of its next
    lanes (the lane table's advisory speed here, and at the entries of the next two lanes)."""
    idx, _ = table.locate(fleet.path[:, 0], fleet.s)
    limit = table.advisory[idx]
    for k in (1, 2):
        room = np.maximum(fleet.path_start[:, k] - fleet.s, 0.0)
        entry = table.advisory[table.offset[fleet.path[:, k]]]
        limit = np.minimum(limit, np.sqrt(entry * entry + 2.0 * ADVISORY_DECEL_MS2 * room))
    return limit


def sample_paths(fleet: Fleet, table: LaneTable, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre-line points (R,K,2) and headings (R,K) at SAMPLE_OFFSETS_M ahead on the paths of `rows`."""
    r = len(rows)
    dist = fleet.s[rows, None] + SAMPLE_OFFSETS_M[None, :]
    # One searchsorted over all rows at once: rows are made disjoint by a large per-row offset.
    row_offset = np.arange(r)[:, None] * ROW_SPAN_M
    ends = np.minimum(fleet.path_end[rows], ROW_SPAN_M * 0.5) + row_offset
    flat = np.searchsorted(ends.ravel(), (dist + row_offset).ravel(), side="right").reshape(r, N_SAMPLES)
    k = np.minimum(flat - np.arange(r)[:, None] * PATH_LANES, PATH_LANES - 1)
    lane = np.take_along_axis(fleet.path[rows], k, axis=1)
    start = np.take_along_axis(fleet.path_start[rows], k, axis=1)
    if not np.isfinite(start).all():  # past a dead end: measure from the last real lane's start
        last = fleet.path_start[rows, fleet.path_count[rows] - 1][:, None]
        start = np.where(np.isfinite(start), start, last)
    idx, frac = table.locate(lane, dist - start)
    return table.xy[idx] + table.dxy[idx] * frac[..., None], table.yaw[idx]
