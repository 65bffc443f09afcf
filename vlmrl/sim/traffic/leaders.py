"""Leader searches: for each vehicle, the nearest vehicle (or the ego) ahead on its path, through junctions.

Two searches run every step. In lane coordinates, vehicles (and the ego when it drives along a lane) sorted
by (lane, s) and one searchsorted give each vehicle the first one ahead on the lanes of its path; a vehicle
on a diverging connector also counts on its siblings' lanes while they overlap. Where lanes cannot place
the ego (off a lane, inside a junction), points sampled along each path are tested against its box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.fleet import Fleet, Roster
from vlmrl.sim.traffic.interface import Obstacle
from vlmrl.sim.traffic.paths import LOOKAHEAD_M, SAMPLE_OFFSETS_M, sample_paths

LANE_KEY_SPAN_M = 1e5  # sort key = lane * span + s (every lane is shorter than the span)
LEADER_COLUMNS = 6  # path lanes searched for a leader (Town02's shortest lane is 11 m: >= 55 m ahead)


@dataclass(eq=False)
class Leaders:
    """Each vehicle's leader this step: what it follows with IDM (and what junctions and deadlocks read)."""

    slot: np.ndarray  # int64 (N,) the leader's slot, N = the ego, -1 = none
    gap: np.ndarray  # float64 (N,) m, bumper to bumper along the path; inf = none
    speed: np.ndarray  # float64 (N,) m/s, the leader's speed along the path


def path_leaders(fleet: Fleet, table: LaneTable, roster: Roster, ego: Obstacle | None) -> Leaders:
    """Leaders found in lane coordinates: the nearest vehicle ahead on the lanes of each path.

    Vehicles (and the ego, when it drives along a lane) are sorted by (lane, s); one searchsorted
    finds, for every path lane of every vehicle, the first vehicle on it (on its own lane: the first
    one ahead of it). A vehicle on a lane that starts where a path lane starts (a diverging
    connector) also counts on that path lane while it is still within their common first stretch.
    With an ego the roster must have been loaded this step.
    """
    n = fleet.n
    leaders = Leaders(np.full(n, -1, dtype=np.int64), np.full(n, np.inf), np.zeros(n))
    if ego is None:
        lane0, s, half_length, speed = fleet.path[:, 0], fleet.s, fleet.extent[:, 0], fleet.speed
        active = fleet.active
    else:  # the ego is entry n of the roster
        lane0, s, half_length, speed, active = roster.lane, roster.s, roster.half, roster.speed, roster.valid
    sib = table.siblings[lane0]
    shared = (sib >= 0) & (s[:, None] - half_length[:, None] < table.sibling_overlap[lane0]) & active[:, None]
    owner = np.concatenate([active.nonzero()[0], shared.nonzero()[0]])
    if owner.size < 2:
        return leaders
    keys = np.concatenate([lane0[active], sib[shared]]) * LANE_KEY_SPAN_M + s[owner]
    order = np.argsort(keys)
    keys, owner = keys[order], owner[order]
    lanes = fleet.path[:, :LEADER_COLUMNS]
    floor = np.full((n, LEADER_COLUMNS), -1.0)
    floor[:, 0] = fleet.s
    low = lanes * LANE_KEY_SPAN_M
    found = np.minimum(np.searchsorted(keys, (low + floor).ravel(), side="right"), len(keys) - 1)
    found = found.reshape(n, LEADER_COLUMNS)
    hit_keys = keys[found]
    on_lane = (hit_keys < low + LANE_KEY_SPAN_M) & (hit_keys > low + floor) & (owner[found] != roster.rows)
    column = np.argmax(on_lane, axis=1)
    rows = (on_lane[roster.rows[:, 0], column] & fleet.active).nonzero()[0]
    if rows.size == 0:
        return leaders
    column = column[rows]
    entry = found[rows, column]
    leader = owner[entry]
    along = fleet.path_start[rows, column] + (keys[entry] - low[rows, column]) - fleet.s[rows]
    leaders.gap[rows] = np.maximum(along - fleet.extent[rows, 0] - half_length[leader], 0.0)
    leaders.slot[rows] = leader
    leaders.speed[rows] = speed[leader]
    return leaders


def needs_geometric_search(ego: Obstacle | None) -> bool:
    """Whether lane coordinates may miss the ego: it drives along no lane, or stands in a junction."""
    return ego is not None and (ego.lane < 0 or ego.connectors.size > 0)


def geometric_ego_leader(
    fleet: Fleet, table: LaneTable, leaders: Leaders, ego: Obstacle, lateral_margin_m: float
) -> None:
    """Make the ego the leader of the vehicles whose path runs into its box closer than their leader.

    For where lane coordinates cannot place the ego (off a lane, in a junction): points every
    SAMPLE_STEP_M along each nearby path are tested against the ego's box inflated by the vehicle's half
    width plus lateral_margin_m.
    """
    dx = ego.xy[0] - fleet.xy[:, 0]
    dy = ego.xy[1] - fleet.xy[:, 1]
    radius = float(np.hypot(*ego.extent))
    reach = LOOKAHEAD_M + radius + fleet.extent[:, 1]
    ahead = dx * np.cos(fleet.yaw) + dy * np.sin(fleet.yaw)
    near = (dx * dx + dy * dy < reach * reach) & (ahead > -radius - fleet.extent[:, 0]) & fleet.active
    rows = near.nonzero()[0]
    if rows.size == 0:
        return
    samples_xy, samples_yaw = sample_paths(fleet, table, rows)
    cos_e, sin_e = np.cos(ego.yaw_rad), np.sin(ego.yaw_rad)
    rel_x = samples_xy[..., 0] - ego.xy[0]
    rel_y = samples_xy[..., 1] - ego.xy[1]
    inflate = (fleet.extent[rows, 1] + lateral_margin_m)[:, None]
    hit = (np.abs(rel_x * cos_e + rel_y * sin_e) < ego.extent[0] + inflate) & (
        np.abs(rel_y * cos_e - rel_x * sin_e) < ego.extent[1] + inflate
    )
    first = np.argmax(hit, axis=1)
    keep = hit[np.arange(len(rows)), first]
    if not keep.any():
        return
    local, first = keep.nonzero()[0], first[keep]
    rows = rows[local]
    path_yaw = samples_yaw[local, first]
    cos_p, sin_p = np.cos(path_yaw), np.sin(path_yaw)
    offset = ego.xy[None, :] - samples_xy[local, first]
    cos_rel = cos_e * cos_p + sin_e * sin_p
    sin_rel = sin_e * cos_p - cos_e * sin_p
    half_along = ego.extent[0] * np.abs(cos_rel) + ego.extent[1] * np.abs(sin_rel)
    gaps = (
        SAMPLE_OFFSETS_M[first]
        + offset[:, 0] * cos_p
        + offset[:, 1] * sin_p
        - half_along
        - fleet.extent[rows, 0]
    )
    gaps = np.maximum(gaps, 0.0)
    closer = gaps < leaders.gap[rows]
    rows = rows[closer]
    leaders.gap[rows] = gaps[closer]
    leaders.slot[rows] = fleet.n
    leaders.speed[rows] = np.maximum(ego.speed_ms * cos_rel[closer], 0.0)
