"""The paper's driving metrics (Sec. 5.2; reference spec 5.4), per episode and over a set of episodes.

Training (`EpisodeRecord`, `summarize`): AS average speed (km/h, standing time included), RC routes
completed in the episode, TD distance driven (m), CS collision speed (km/h, 0 without a collision,
averaged over all episodes as the reference does), CR fraction of episodes ended by a collision, ICT
env steps since the previous collision of the same env (over collided episodes only), DCF collisions
per km and TCF collisions per 1,000 steps (per episode, then averaged). DCF floors the distance at
1 m: the reference divided by zero.

Evaluation on fixed routes (`RouteEpisode`, `summarize_routes`): the same metrics with RC the fraction
of the route driven (clipped at 1), TD summed over one pass of the routes (as the reference), SR the
fraction of episodes ending within 5 m of the route's final waypoint, and, computed on our simulator,
a CARLA-Leaderboard-1.0-style driving score (route completion x infraction penalty), infractions per
km, arrival rate and strict success. docs/metrics.md gives every formula and its source. Both kinds of
record keep a vehicle collision's manner (rear-end, angle, ...: the env's info["collision_manner"]) and
whether the car hit stood; `collisions_by_manner` counts them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from vlmrl.core.collision_manner import COLLISION_MANNERS, Manner
from vlmrl.core.state import CollisionKind, DrivingState, Termination

METRIC_NAMES = ("AS", "RC", "TD", "CS", "CR", "ICT", "DCF", "TCF")
MIN_DISTANCE_KM = 1e-3


@dataclass
class EpisodeRecord:
    """One finished episode."""

    steps: int
    average_speed_kmh: float
    routes_completed: float
    distance_m: float
    collided: bool
    collision_speed_kmh: float
    inter_collision_steps: float  # NaN without a collision
    termination: int
    collision_manner: str | None = None  # a COLLISION_MANNERS name for a vehicle collision, else None
    collision_partner_standing: bool | None = None  # the car hit stood; None if unknown or no collision
    scripted: bool = False  # the episode ran the training scenario (env.training_scenario)

    def to_dict(self) -> dict:
        """The record as a plain dict (for trainer.json)."""
        return asdict(self)


class EpisodeAccumulator:
    """Running sums of one env's current episode; `step` returns the record when the episode ends."""

    def __init__(self) -> None:
        self.total_steps = 0  # every step of this env, across episodes (for ICT)
        self.last_collision_step = 0
        self._reset_episode()

    def _reset_episode(self) -> None:
        self.steps = 0
        self.speed_sum = 0.0
        self.collision_speed_kmh: float | None = None  # of the episode's first collision
        self.inter_collision_steps = float("nan")
        self.manner: Manner | None = None  # of the episode's first collision, when it hit a vehicle

    def step(self, state: DrivingState, done: bool, manner: Manner | None = None) -> EpisodeRecord | None:
        """Add one step (`manner`: the step's info["collision_manner"], if any); the finished episode's
        record when `done`, else None."""
        self.total_steps += 1
        self.steps += 1
        self.speed_sum += float(state.speed_kmh)
        if bool(state.collided) and self.collision_speed_kmh is None:
            self.collision_speed_kmh = float(state.collision_speed_kmh)
            self.manner = manner
            self.inter_collision_steps = float(self.total_steps - self.last_collision_step)
            self.last_collision_step = self.total_steps
        if not done:
            return None
        record = EpisodeRecord(
            steps=self.steps,
            average_speed_kmh=self.speed_sum / self.steps,
            routes_completed=float(state.routes_completed),
            distance_m=float(state.distance_driven_m),
            collided=self.collision_speed_kmh is not None,
            collision_speed_kmh=self.collision_speed_kmh or 0.0,
            inter_collision_steps=self.inter_collision_steps,
            termination=int(state.termination),
            collision_manner=self.manner[0] if self.manner is not None else None,
            collision_partner_standing=self.manner[1] if self.manner is not None else None,
        )
        self._reset_episode()
        return record

    def state_dict(self) -> dict:
        """The episode in progress, for a resumable checkpoint."""
        return {"total_steps": self.total_steps, "last_collision_step": self.last_collision_step}

    def load_state_dict(self, saved: dict) -> None:
        """Continue the episode a checkpoint saved."""
        self.total_steps = int(saved["total_steps"])
        self.last_collision_step = int(saved["last_collision_step"])


def summarize(records: list[EpisodeRecord]) -> dict[str, float]:
    """The eight metrics over `records` (NaN where undefined: no episodes, or ICT without collisions)."""
    if not records:
        return dict.fromkeys(METRIC_NAMES, float("nan"))
    collided = np.array([r.collided for r in records], dtype=float)
    distance_km = np.array([r.distance_m for r in records]) / 1000.0
    steps = np.array([r.steps for r in records], dtype=float)
    intervals = np.array([r.inter_collision_steps for r in records if r.collided])
    return {
        "AS": float(np.mean([r.average_speed_kmh for r in records])),
        "RC": float(np.mean([r.routes_completed for r in records])),
        "TD": float(np.mean(distance_km * 1000.0)),
        "CS": float(np.mean([r.collision_speed_kmh for r in records])),
        "CR": float(collided.mean()),
        "ICT": float(intervals.mean()) if len(intervals) else float("nan"),
        "DCF": float(np.mean(collided / np.maximum(distance_km, MIN_DISTANCE_KM))),
        "TCF": float(np.mean(1000.0 * collided / steps)),
    }


def termination_shares(records: list[EpisodeRecord]) -> dict[str, float]:
    """The fraction of `records` that each reason ended (keys: Termination names in lower case; NaN
    without episodes): which failure a low collision rate hides, e.g. leaving the route first."""
    ends = np.array([r.termination for r in records])
    return {
        reason.name.lower(): float(np.mean(ends == reason)) if len(ends) else float("nan")
        for reason in Termination
        if reason != Termination.NONE
    }


# ---------------------------------------------------------------------------------------------------
# Evaluation on fixed routes: the paper's test metrics and a CARLA-Leaderboard-style driving score.

SUCCESS_RADIUS_M = 5.0  # success: the episode ends within this distance of the route's final waypoint
OFF_ROUTE_LANES_M = 3.0  # metres driven farther than this from the route's lane centre are outside its lanes
ROUTE_DEVIATION_M = 30.0  # leaderboard 1.0: farther than this from the route ends the route

# Infraction penalty coefficients of CARLA Leaderboard 1.0, as published in carla-simulator/leaderboard
# (leaderboard/utils/statistics_manager.py, commit e4f85712d8c6a400846649dca4000e0597cbe20e: collision
# with a pedestrian 0.50, with a vehicle 0.60, with the static layout 0.65, running a red light 0.70, a
# stop sign 0.80). Earlier 2020 revisions of that file used 0.80/0.70/0.50/0.90/0.95; leaderboard 2.x
# changed the rules again. A pedestrian hit is measured with env.pedestrians > 0, a red light with
# env.traffic_lights observe or obey (the embedded simulator has no stop signs).
LEADERBOARD_VERSION = (
    "CARLA Leaderboard 1.0 (carla-simulator/leaderboard leaderboard/utils/statistics_manager.py, "
    "commit e4f85712d8c6a400846649dca4000e0597cbe20e)"
)
INFRACTION_PENALTIES = {
    "collisions_pedestrian": 0.50,
    "collisions_vehicle": 0.60,
    "collisions_layout": 0.65,
    "red_light": 0.70,
    "stop_infraction": 0.80,
}
OUTSIDE_ROUTE_LANES = "outside_route_lanes"  # penalty: 1 - the fraction of the route driven outside its lanes
ROUTE_ENDING_INFRACTIONS = ("route_dev", "vehicle_blocked", "route_timeout")  # end the route, no coefficient
INFRACTION_KINDS = (*INFRACTION_PENALTIES, OUTSIDE_ROUTE_LANES, *ROUTE_ENDING_INFRACTIONS)
ROUTE_DEVIATION = (
    "route_deviation"  # the evaluation's own end (not an env termination): see ROUTE_DEVIATION_M
)
COLLISION_INFRACTIONS = {
    CollisionKind.PEDESTRIAN: "collisions_pedestrian",
    CollisionKind.VEHICLE: "collisions_vehicle",
    CollisionKind.STATIC: "collisions_layout",
}
ENDING_INFRACTIONS = {
    ROUTE_DEVIATION: "route_dev",
    Termination.STALLED.name.lower(): "vehicle_blocked",
    Termination.TIME_LIMIT.name.lower(): "route_timeout",
    Termination.DISTANCE.name.lower(): "route_timeout",
}
RED_LIGHT = "red_light"  # the infraction of running a red light (each light once per episode)
ROUTE_METRIC_NAMES = (
    "SR",
    "RC",
    "TD",
    "AS",
    "CS",
    "CR",
    "ICT",
    "DCF",
    "TCF",
    "DS",
    "IP",
    "arrival_rate",
    "strict_success_rate",
    "infractions_per_km",
)


@dataclass
class RouteEpisode:
    """One evaluation episode on one fixed route: where it ran and what happened (JSON-ready)."""

    map: str
    traffic: str
    seed: int  # the evaluation seed (the episode's world seed is `episode_seed`)
    route_index: int
    repeat: int  # 0..N-1: the N episodes per route and seed
    start: int
    goal: int
    episode_seed: int
    route_length_m: float
    steps: int
    termination: str  # a Termination name in lower case, or "route_deviation"
    success: bool  # ended within SUCCESS_RADIUS_M of the route's final waypoint
    route_completion: float  # fraction of the route driven, clipped at 1
    distance_m: float
    average_speed_kmh: float
    collided: bool
    collision_kind: str | None  # "vehicle", "pedestrian" or "static" (kerb, obstacle, leaving the road)
    collision_speed_kmh: float  # 0 without a collision
    collision_step: int | None  # the episode step of the first collision
    off_route_m: float  # metres driven farther than OFF_ROUTE_LANES_M from the route's lane centre
    infractions: list[str] = field(default_factory=list)  # leaderboard kinds, in the order they happened
    red_lights_run: int = 0  # red lights the ego ran (each light once), with env.traffic_lights on
    collision_manner: str | None = None  # a COLLISION_MANNERS name for a vehicle collision, else None
    collision_partner_standing: bool | None = None  # the car hit stood; None if unknown or no collision

    def to_dict(self) -> dict:
        """The record as a plain dict (eval.json's `records`)."""
        return asdict(self)


def collisions_by_manner(records: Sequence[RouteEpisode | EpisodeRecord]) -> dict[str, dict[str, int]]:
    """Per COLLISION_MANNERS name: how many of `records` (evaluation or training episodes) had their
    vehicle collision that way, and in how many of those the car hit stood (a queue run into, say)."""
    counts = {manner: {"collisions": 0, "partner_standing": 0} for manner in COLLISION_MANNERS}
    for record in records:
        if record.collision_manner is not None:
            counts[record.collision_manner]["collisions"] += 1
            counts[record.collision_manner]["partner_standing"] += bool(record.collision_partner_standing)
    return counts


def manner_shares(records: Sequence[RouteEpisode | EpisodeRecord]) -> dict[str, float]:
    """The fraction of `records` whose vehicle collision had each manner, and (`partner_standing`) whose
    car hit stood, whatever the manner (NaN without records): which crashes a collision rate is made of."""
    counts = collisions_by_manner(records)
    shares = {m: n["collisions"] / len(records) if records else float("nan") for m, n in counts.items()}
    standing = sum(n["partner_standing"] for n in counts.values())
    return shares | {"partner_standing": standing / len(records) if records else float("nan")}


def route_completion(routes_completed: float) -> float:
    """RC of an evaluation episode: the fraction of its route driven, clipped to [0, 1] (the reference)."""
    return min(max(float(routes_completed), 0.0), 1.0)


def outside_route_fraction(off_route_m: float, route_length_m: float) -> float:
    """The fraction of the route's length driven outside its lanes, in [0, 1] (leaderboard 1.0)."""
    return min(max(off_route_m, 0.0) / max(route_length_m, 1.0), 1.0)


def infraction_penalty(infractions: list[str], outside_fraction: float = 0.0) -> float:
    """Product of the infractions' coefficients and (1 - the fraction driven outside the route's lanes)."""
    unknown = set(infractions) - set(INFRACTION_KINDS)
    if unknown:
        raise ValueError(f"unknown infraction kind(s) {sorted(unknown)}: use {', '.join(INFRACTION_KINDS)}")
    penalty = float(np.prod([INFRACTION_PENALTIES.get(kind, 1.0) for kind in infractions]))
    return penalty * (1.0 - min(max(outside_fraction, 0.0), 1.0))


def driving_score(completion: float, infractions: list[str], outside_fraction: float = 0.0) -> float:
    """Leaderboard-1.0-style driving score of one route in [0, 1]: completion x infraction penalty."""
    return route_completion(completion) * infraction_penalty(infractions, outside_fraction)


def episode_infractions(
    collision_kind: int | None, termination: str, off_route_m: float, red_lights: int = 0
) -> list[str]:
    """The leaderboard infractions of one episode in the order they happened: the red lights it ran
    (a collision ends the episode, so they came first), its collision, driving outside the route's
    lanes, and what ended it early (blocked, timed out, deviated)."""
    found = [RED_LIGHT] * red_lights
    if collision_kind is not None and CollisionKind(collision_kind) != CollisionKind.NONE:
        found.append(COLLISION_INFRACTIONS[CollisionKind(collision_kind)])
    if off_route_m > 0.0:
        found.append(OUTSIDE_ROUTE_LANES)
    if termination in ENDING_INFRACTIONS:
        found.append(ENDING_INFRACTIONS[termination])
    return found


class RouteEpisodeAccumulator:
    """Running sums of one evaluation episode; `finish` returns its RouteEpisode."""

    def __init__(self) -> None:
        self.steps = 0
        self.speed_sum = 0.0
        self.off_route_m = 0.0
        self.collision: tuple[int, float, int] | None = None  # kind, speed km/h, step of the first one
        self.manner: Manner | None = None  # info["collision_manner"] of the first one
        self.red_lights_run = 0
        self.state: DrivingState | None = None

    def step(self, state: DrivingState, red_lights_run: int = 0, manner: Manner | None = None) -> None:
        """Add one step of the evaluation episode; `red_lights_run` is the env's count so far in the
        episode (its info["red_lights_run"], 0 with traffic lights off), `manner` the step's
        info["collision_manner"] (on a vehicle collision)."""
        self.steps += 1
        self.red_lights_run = max(self.red_lights_run, int(red_lights_run))
        self.speed_sum += float(state.speed_kmh)
        if abs(float(state.lateral_offset_m)) > OFF_ROUTE_LANES_M:
            self.off_route_m += float(state.distance_step_m)
        if bool(state.collided) and self.collision is None:
            self.collision = (int(state.collision_kind), float(state.collision_speed_kmh), self.steps)
            self.manner = manner
        self.state = state

    def finish(self, termination: str, **where) -> RouteEpisode:
        """The record; `where` holds the fields that say where it ran (map, traffic, seed, route ...)."""
        if self.state is None:
            raise ValueError("an episode needs at least one step")
        kind, speed, step = self.collision if self.collision is not None else (None, 0.0, None)
        manner, standing = self.manner if self.manner is not None else (None, None)
        return RouteEpisode(
            **where,
            steps=self.steps,
            termination=termination,
            success=bool(self.state.success),
            route_completion=route_completion(float(self.state.routes_completed)),
            distance_m=float(self.state.distance_driven_m),
            average_speed_kmh=self.speed_sum / self.steps,
            collided=kind is not None,
            collision_kind=CollisionKind(kind).name.lower() if kind is not None else None,
            collision_speed_kmh=speed,
            collision_step=step,
            off_route_m=self.off_route_m,
            infractions=episode_infractions(kind, termination, self.off_route_m, self.red_lights_run),
            red_lights_run=self.red_lights_run,
            collision_manner=manner,
            collision_partner_standing=standing,
        )


def episode_driving_score(record: RouteEpisode) -> float:
    """The driving score of one recorded episode."""
    outside = outside_route_fraction(record.off_route_m, record.route_length_m)
    return driving_score(record.route_completion, record.infractions, outside)


def episode_penalty(record: RouteEpisode) -> float:
    """The infraction penalty of one recorded episode."""
    return infraction_penalty(
        record.infractions, outside_route_fraction(record.off_route_m, record.route_length_m)
    )


def infraction_counts(records: list[RouteEpisode]) -> dict[str, int]:
    """How many infractions of each kind `records` hold (red lights and pedestrian hits among them)."""
    return {kind: sum(r.infractions.count(kind) for r in records) for kind in INFRACTION_KINDS}


def infractions_per_km(records: list[RouteEpisode]) -> dict[str, float]:
    """Infractions of each kind (and `total`) per km of route driven, pooled over `records`; the
    route km of an episode are route completion x route length, floored at 1 m (leaderboard 1.0)."""
    km = sum(max(r.route_completion * r.route_length_m / 1000.0, MIN_DISTANCE_KM) for r in records)
    counts = infraction_counts(records)
    rates = {kind: count / km if records else float("nan") for kind, count in counts.items()}
    rates["total"] = sum(counts.values()) / km if records else float("nan")
    return rates


def _passes(records: list[RouteEpisode]) -> list[list[RouteEpisode]]:
    """Records grouped by one drive over the route set (map, traffic, seed, repeat), by route index."""
    groups: dict[tuple, list[RouteEpisode]] = {}
    for record in records:
        groups.setdefault((record.map, record.traffic, record.seed, record.repeat), []).append(record)
    return [sorted(group, key=lambda r: r.route_index) for group in groups.values()]


def collision_intervals(records: list[RouteEpisode]) -> list[int]:
    """ICT samples: steps from the previous collision (or the start) of the same pass over the routes,
    driven in route order, to each collision (the reference counts env steps across episodes)."""
    intervals = []
    for group in _passes(records):
        since = 0
        for record in group:
            if record.collision_step is not None:
                intervals.append(since + record.collision_step)
                since = record.steps - record.collision_step
            else:
                since += record.steps
    return intervals


def summarize_routes(records: list[RouteEpisode]) -> dict[str, Any]:
    """The evaluation metrics over `records` (NaN where undefined): see the module docstring."""
    if not records:
        nan = dict.fromkeys(ROUTE_METRIC_NAMES, float("nan"))
        return {
            "episodes": 0,
            **nan,
            "infractions_per_km": infractions_per_km([]),
            "infraction_counts": infraction_counts([]),
        }
    collided = np.array([r.collided for r in records], dtype=float)
    distance_km = np.array([r.distance_m for r in records]) / 1000.0
    steps = np.array([r.steps for r in records], dtype=float)
    intervals = collision_intervals(records)
    arrived = np.array([r.route_completion >= 1.0 for r in records])
    clean = np.array([r.success and not r.infractions for r in records])
    return {
        "episodes": len(records),
        "SR": float(np.mean([r.success for r in records])),
        "RC": float(np.mean([r.route_completion for r in records])),
        "TD": float(np.mean([sum(r.distance_m for r in group) for group in _passes(records)])),
        "AS": float(np.mean([r.average_speed_kmh for r in records])),
        "CS": float(np.mean([r.collision_speed_kmh for r in records])),
        "CR": float(collided.mean()),
        "ICT": float(np.mean(intervals)) if intervals else float("nan"),
        "DCF": float(np.mean(collided / np.maximum(distance_km, MIN_DISTANCE_KM))),
        "TCF": float(np.mean(1000.0 * collided / steps)),
        "DS": float(np.mean([episode_driving_score(r) for r in records])),
        "IP": float(np.mean([episode_penalty(r) for r in records])),
        "arrival_rate": float(arrived.mean()),
        "strict_success_rate": float(clean.mean()),
        "infractions_per_km": infractions_per_km(records),
        "infraction_counts": infraction_counts(records),
    }


def route_termination_shares(records: list[RouteEpisode]) -> dict[str, float]:
    """The fraction of evaluation episodes each end reason ended (lower-case names; NaN without any)."""
    reasons = [r.name.lower() for r in Termination if r != Termination.NONE] + [ROUTE_DEVIATION]
    ends = [r.termination for r in records]
    return {reason: ends.count(reason) / len(ends) if ends else float("nan") for reason in reasons}
