"""Upkeep of the fleet: stopped-time accounting, and removing crashed, stuck and deadlocked vehicles.

Removed vehicles are respawned away from the ego; empty slots are retried about once a second. Stopped
time is accumulated every step, before any removal, so that gridlock stays visible in the statistics.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from vlmrl.sim.lanes import LaneTable
from vlmrl.sim.traffic.fleet import Fleet
from vlmrl.sim.traffic.interface import Obstacle, TrafficParams
from vlmrl.sim.traffic.junctions import deadlocked, revoke_stale
from vlmrl.sim.traffic.leaders import Leaders
from vlmrl.sim.traffic.spawning import Spawner

STOPPED_MS = 0.1  # slower than this counts as standing still


class Removals(NamedTuple):
    """Counts of one upkeep pass."""

    respawned: int = 0  # vehicles put in anew (removed ones and empty slots filled)
    stuck: int = 0  # removed for standing still longer than TrafficParams.stuck_timeout_s
    deadlocks: int = 0  # removed to break a cycle of vehicles waiting on each other


def count_stopped_time(fleet: Fleet, dt: float, waiting: np.ndarray | None = None) -> float:
    """Add dt to the stopped time of standing vehicles (reset for moving ones); returns the longest, s.
    Vehicles `waiting` (N,) for a traffic light keep their stopped time: waiting for green is no jam."""
    standing = fleet.speed < STOPPED_MS
    if waiting is None:
        fleet.stopped_s = np.where(standing, fleet.stopped_s + dt, 0.0)
    else:
        fleet.stopped_s = np.where(standing, fleet.stopped_s + np.where(waiting, 0.0, dt), 0.0)
    fleet.stopped_s[~fleet.active] = 0.0
    return float(fleet.stopped_s.max(initial=0.0))


def maintain(
    fleet: Fleet,
    table: LaneTable,
    spawner: Spawner,
    leaders: Leaders,
    params: TrafficParams,
    time_s: float,
    elapsed_s: float,
    rng: np.random.Generator,
    ego: Obstacle | None,
) -> Removals:
    """Respawn crashed (after their freeze), stuck and deadlocked vehicles; take back stale grants; retry
    each empty slot with probability elapsed_s (the time since the last pass, s: about once a second)."""
    leaving = fleet.active & (fleet.crashed_until <= time_s)
    stuck = fleet.active & (fleet.stopped_s > params.stuck_timeout_s) & ~leaving
    cyclic = deadlocked(fleet, leaders, params.deadlock_s) & ~leaving & ~stuck
    respawned = 0
    for slot in (leaving | stuck | cyclic).nonzero()[0]:
        spawner.respawn(fleet, int(slot), rng, ego)
        respawned += 1
    revoke_stale(fleet, table, time_s, params.grant_patience_s)
    for slot in (~fleet.active).nonzero()[0] if not fleet.active.all() else ():
        if rng.random() < elapsed_s:
            spawner.respawn(fleet, int(slot), rng, ego)
            respawned += 1
    return Removals(respawned, int(stuck.sum()), int(cyclic.sum()))
