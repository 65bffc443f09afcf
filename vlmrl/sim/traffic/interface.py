"""What the world hands the traffic and gets back: its parameters, the ego as an obstacle, a step's events."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrafficParams:
    """Behaviour of the background vehicles."""

    speed_limit_ms: float = 30.0 / 3.6  # the towns' urban limit
    desired_speed_range: tuple[float, float] = (0.75, 1.0)  # per-vehicle fraction of the limit
    lateral_margin_m: float = 0.3  # clearance added to both half widths when looking for obstacles
    approach_margin_m: float = 10.0  # a junction is requested this far beyond the braking distance
    grant_patience_s: float = 5.0  # a granted vehicle stopped this long before the junction gives it up
    deadlock_s: float = 3.0  # vehicles stopped in a cycle of leaders this long: one is removed
    stuck_timeout_s: float = 30.0  # a vehicle stopped this long is removed
    crash_freeze_s: float = 1.0  # crashed vehicles stay (stopped) this long, then are removed
    spawn_clearance_m: float = 20.0  # no other vehicle this close to a spawn point
    respawn_ego_distance_m: float = 40.0  # respawns happen at least this far from the ego
    spawn_ego_distance_m: float = 10.0  # initial spawns keep this far from the ego


@dataclass
class Obstacle:
    """The ego as seen by traffic: a box, a speed and the connector lanes it stands on."""

    xy: np.ndarray  # float64 (2,) m, box centre
    yaw_rad: float
    extent: np.ndarray  # float64 (2,) m, half length and half width
    speed_ms: float
    connectors: np.ndarray  # int64 (C,) connector lanes it stands on
    lane: int = -1  # the lane it drives along (heading agrees, close to the centre), -1 if none
    s: float = 0.0  # m, its distance along that lane


@dataclass(frozen=True, slots=True)
class TrafficEvents:
    """What one traffic step did, for the world's statistics and the ego's collision reports."""

    crashes: tuple[tuple[int, int], ...] = ()  # slot pairs of background vehicles that started touching
    ego_contacts: tuple[int, ...] = ()  # slots of the vehicles touching the ego
    respawned: int = 0  # vehicles put in anew (after a dead end, a crash, stuck, a deadlock, an empty slot)
    stuck: int = 0  # vehicles removed for standing still longer than TrafficParams.stuck_timeout_s
    deadlocks: int = 0  # vehicles removed to break a cycle of vehicles waiting on each other
    red_light_runs: int = 0  # vehicles whose front crossed a stop line while its light was red
