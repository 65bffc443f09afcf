"""The paper's driving metrics (Sec. 5.2; reference spec 5.4), per episode and over a set of episodes.

AS average speed (km/h, standing time included), RC routes completed in the episode, TD distance
driven (m), CS collision speed (km/h, 0 without a collision, averaged over all episodes as the
reference does), CR fraction of episodes ended by a collision, ICT env steps since the previous
collision of the same env (over collided episodes only), DCF collisions per km and TCF collisions per
1,000 steps (per episode, then averaged). DCF floors the distance at 1 m: the reference divided by zero.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from vlmrl.core.state import DrivingState, Termination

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

    def to_dict(self) -> dict:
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

    def step(self, state: DrivingState, done: bool) -> EpisodeRecord | None:
        self.total_steps += 1
        self.steps += 1
        self.speed_sum += float(state.speed_kmh)
        if bool(state.collided) and self.collision_speed_kmh is None:
            self.collision_speed_kmh = float(state.collision_speed_kmh)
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
        )
        self._reset_episode()
        return record

    def state_dict(self) -> dict:
        return {"total_steps": self.total_steps, "last_collision_step": self.last_collision_step}

    def load_state_dict(self, saved: dict) -> None:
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
