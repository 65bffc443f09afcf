"""Junction reservations, first come, first served, and the cycles of vehicles waiting on each other.

A vehicle approaching a junction asks for the connector lanes it will drive (its next crossing); it is
granted them unless a vehicle holding a conflicting connector (from the lane table's conflict matrix:
listed conflicts plus centre lines that come close), or the ego standing on one, is inside. A vehicle
without a grant stops at the junction entry; a grant is held until the vehicle's rear leaves the
junction, so a vehicle inside is never stopped by a later arrival. With traffic lights, a vehicle that
must stop at a light's line (stoplines) holds there, asks for nothing beyond it and gives back what it
held there, so a red approach never blocks a green one.
"""

from __future__ import annotations

import numpy as np

from vlmrl.sim.idm import IdmParams
from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.fleet import Fleet
from vlmrl.sim.traffic.interface import Obstacle, TrafficParams
from vlmrl.sim.traffic.leaders import Leaders
from vlmrl.sim.traffic.paths import find_next_crossing
from vlmrl.sim.traffic.stoplines import SignalStops

EXIT_MOVING_MS = 1.0  # a vehicle beyond the junction this fast will make room
HEAD_DISTANCE_M = 6.0  # a queue head this close to its junction claims its turn
DEADLOCK_GAP_M = 8.0  # only a leader this close blocks (a leader found around a loop does not)
STALE_MARGIN_M = 0.5  # a grant is taken back only from a vehicle this far before its crossing
LINE_EPS_M = 0.01  # a crossing starting this close to a stop line starts at it


def junction_control(
    fleet: Fleet,
    table: LaneTable,
    leaders: Leaders,
    params: TrafficParams,
    idm: IdmParams,
    time_s: float,
    ego: Obstacle | None,
    grant: bool,
    stops: SignalStops | None = None,
) -> np.ndarray:
    """Each vehicle's gap (N,) m to the stop line of a junction it may not enter yet (inf: none);
    with `grant`, crossings are granted first (first come, first served). With `stops` (traffic
    lights), the line of a light a vehicle must stop at holds it too, once it is that close, and
    no crossing beyond that line is granted.

    A vehicle asks once it is within braking distance + a margin of its next crossing. The queue head
    of each approach that is close to the line claims the crossing in arrival order: a later vehicle
    may not take a crossing that conflicts with an earlier waiting head's, so nobody starves. Nobody
    enters while a stopped vehicle beyond the junction leaves no room to clear it (gridlock).
    """
    to_line = fleet.next_start - (fleet.s + fleet.extent[:, 0])
    braking = fleet.speed**2 / (2.0 * idm.comfort_decel_ms2) + fleet.speed * idm.time_headway_s
    asking = fleet.active & (fleet.held[:, 1, 0] < 0) & (to_line < braking + params.approach_margin_m)
    line_gap = np.where(asking, np.maximum(to_line, 0.0), np.inf)
    at_light = None
    if stops is not None:
        near = stops.stop & (stops.line_m < braking + params.approach_margin_m)
        line_gap = np.where(near, np.minimum(line_gap, stops.line_m), line_gap)
        at_light = near & (stops.line_m <= to_line + LINE_EPS_M)  # the light's line is at its crossing
    if not grant:  # grants are decided every few steps only; stop lines hold in between
        return line_gap
    candidates = asking.nonzero()[0]
    if candidates.size == 0:
        fleet.arrival[:] = np.inf
        return line_gap
    groups = fleet.next_group[candidates]
    leader = leaders.slot[candidates]
    held_flat = fleet.held.reshape(fleet.n, -1)
    follows = (leader >= 0) & (leader < fleet.n)
    follows[follows] = (held_flat[leader[follows]] == groups[follows, :1]).any(axis=1)
    queued = (leader >= 0) & (leaders.gap[candidates] < to_line[candidates]) & ~follows
    # Don't block the box: wait before the junction while the vehicle ahead beyond it leaves no room.
    rear_ahead = fleet.s[candidates] + fleet.extent[candidates, 0] + leaders.gap[candidates]
    room = rear_ahead - fleet.next_end[candidates]
    need = 2.0 * fleet.extent[candidates, 0] + idm.jam_gap_m
    no_exit = (leader >= 0) & (room < need) & (leaders.speed[candidates] < EXIT_MOVING_MS)
    head = ~queued & (to_line[candidates] < HEAD_DISTANCE_M)
    was = fleet.arrival[candidates]
    fleet.arrival[:] = np.inf
    fleet.arrival[candidates] = np.where(head, np.where(np.isinf(was), time_s, was), np.inf)
    blocked = _blocked_by_holders(fleet, table, candidates, groups, held_flat, ego)
    if len(candidates) > 1:
        mutual = table.conflict_padded[groups[:, :, None, None], groups[None, None, :, :]].any(axis=(1, 3))
    order = np.lexsort((to_line[candidates], fleet.arrival[candidates])).tolist()
    waits = np.zeros(len(candidates), dtype=bool) if at_light is None else at_light[candidates]
    claimed: list[int] = []
    for idx in order:
        if queued[idx] or no_exit[idx] or waits[idx]:  # none of them may claim: nobody waits on them
            continue
        if blocked[idx] or (claimed and mutual[idx, claimed].any()):
            if head[idx]:
                claimed.append(idx)
            continue
        claimed.append(idx)
        grant_crossing(fleet, table, int(candidates[idx]), time_s)
        line_gap[candidates[idx]] = np.inf
    return line_gap


def _blocked_by_holders(
    fleet: Fleet,
    table: LaneTable,
    candidates: np.ndarray,
    groups: np.ndarray,
    held_flat: np.ndarray,
    ego: Obstacle | None,
) -> np.ndarray:
    """Which candidates' crossings conflict with a connector held by another vehicle or stood on by the ego."""
    owners, cols = (held_flat >= 0).nonzero()
    lanes = held_flat[owners, cols]
    if ego is not None and ego.connectors.size:
        owners = np.append(owners, np.full(ego.connectors.size, fleet.n))
        lanes = np.append(lanes, ego.connectors)
    if not lanes.size:
        return np.zeros(len(candidates), dtype=bool)
    clash = table.conflict_padded[groups[:, :, None], lanes[None, None, :]] & (
        owners[None, None, :] != candidates[:, None, None]
    )
    return clash.any(axis=(1, 2))


def grant_crossing(fleet: Fleet, table: LaneTable, slot: int, time_s: float) -> None:
    """Reserve the vehicle's next crossing (in its first free hold) and look for the one after."""
    k = 0 if fleet.held[slot, 0, 0] < 0 else 1
    fleet.held[slot, k] = fleet.next_group[slot]
    fleet.held_start[slot, k] = fleet.next_start[slot]
    fleet.held_end[slot, k] = fleet.next_end[slot]
    fleet.granted_at[slot] = time_s
    fleet.arrival[slot] = np.inf
    find_next_crossing(fleet, table, slot)


def release_passed(fleet: Fleet) -> None:
    """Free the crossings whose vehicle's rear has left them."""
    rear = fleet.s - fleet.extent[:, 0]
    done = (fleet.held[:, 0, 0] >= 0) & (rear >= fleet.held_end[:, 0])
    for slot in done.nonzero()[0]:
        _drop_first_hold(fleet, slot)
        if fleet.held[slot, 0, 0] >= 0 and rear[slot] >= fleet.held_end[slot, 0]:
            _drop_first_hold(fleet, slot)


def yield_to_lights(fleet: Fleet, table: LaneTable, stops: SignalStops) -> None:
    """Give back the crossings a vehicle holds at or beyond a light's line it must stop at (granted before
    the light turned), so that conflicting approaches that now have green may go."""
    line = fleet.s + fleet.extent[:, 0] + stops.line_m - LINE_EPS_M  # (N,) the line, in path coordinates
    beyond = stops.stop[:, None] & (fleet.held[:, :, 0] >= 0) & (fleet.held_start >= line[:, None])
    for slot in beyond.any(axis=1).nonzero()[0]:
        for k in range(beyond.shape[1] - 1, -1, -1):
            if beyond[slot, k]:
                _clear_hold(fleet, slot, k)
        find_next_crossing(fleet, table, slot)


def revoke_stale(fleet: Fleet, table: LaneTable, time_s: float, patience_s: float) -> None:
    """Take grants back from vehicles stopped before their crossing for patience_s (let others go)."""
    stale = (
        (fleet.held[:, 0, 0] >= 0)
        & (fleet.s + fleet.extent[:, 0] < fleet.held_start[:, 0] - STALE_MARGIN_M)
        & (fleet.stopped_s > patience_s)
        & (time_s - fleet.granted_at > patience_s)
    )
    for slot in stale.nonzero()[0]:
        fleet.held[slot] = -1
        fleet.held_start[slot] = -np.inf
        fleet.held_end[slot] = -np.inf
        find_next_crossing(fleet, table, slot)


def _clear_hold(fleet: Fleet, slot: int, k: int) -> None:
    """Forget held crossing k (the farther one, or the nearer with the farther already forgotten)."""
    fleet.held[slot, k] = -1
    fleet.held_start[slot, k] = -np.inf
    fleet.held_end[slot, k] = -np.inf


def _drop_first_hold(fleet: Fleet, slot: int) -> None:
    """Forget the nearer held crossing; the second one (if any) becomes the first."""
    fleet.held[slot, 0] = fleet.held[slot, 1]
    fleet.held_start[slot, 0] = fleet.held_start[slot, 1]
    fleet.held_end[slot, 0] = fleet.held_end[slot, 1]
    fleet.held[slot, 1] = -1
    fleet.held_start[slot, 1] = -np.inf
    fleet.held_end[slot, 1] = -np.inf


def deadlocked(fleet: Fleet, leaders: Leaders, deadlock_s: float) -> np.ndarray:
    """Mask (N,) of one vehicle per cycle of vehicles, stopped for deadlock_s, that each wait on the next
    (its close leader): removing it lets the cycle move again."""
    n = fleet.n
    waiting = (
        fleet.active
        & (fleet.stopped_s > deadlock_s)
        & (leaders.slot >= 0)
        & (leaders.slot < n)
        & (leaders.gap < DEADLOCK_GAP_M)
    )
    if waiting.sum() < 2:
        return np.zeros(n, dtype=bool)
    nxt = np.where(waiting, leaders.slot, -1)
    nxt = np.where((nxt >= 0) & waiting[np.maximum(nxt, 0)], nxt, -1)
    cur = nxt.copy()
    in_cycle = np.zeros(n, dtype=bool)
    for _ in range(min(n, 8)):
        valid = cur >= 0
        in_cycle |= valid & (cur == np.arange(n))
        cur = np.where(valid, nxt[np.maximum(cur, 0)], -1)
    # Keep the member with the highest id in each cycle: the latest arrival gives way.
    pick = np.zeros(n, dtype=bool)
    for slot in in_cycle.nonzero()[0]:
        member, best = slot, slot
        for _ in range(n):
            member = nxt[member]
            if member == slot:
                break
            if fleet.ids[member] > fleet.ids[best]:
                best = member
        pick[best] = True
    return pick
