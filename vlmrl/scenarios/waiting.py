"""A scripted car that stands until the ego has waited near it, then drives on (the end of queue_ahead and
blocked_junction): it keeps the ego's closest gap while the car stands and when the ego came up."""

from __future__ import annotations

from typing import Any


class StandingCar:
    """Sets the standing car off at `drive_on_ms` wait_s after the ego's gap to it first fell to
    reached_gap_m, or release_by_s into the episode at the latest."""

    def __init__(self, drive_on_ms: float, reached_gap_m: float, wait_s: float, release_by_s: float) -> None:
        self.drive_on_ms = drive_on_ms
        self.reached_gap_m = reached_gap_m
        self.wait_s = wait_s
        self.release_by_s = release_by_s
        self.reached_at_s: float | None = None
        self.approach_speed_kmh: float | None = None  # the ego's speed when it came within reached_gap_m
        self.min_gap_m = float("inf")  # the ego's closest gap to the car while it stood
        self.drove_on_at_s: float | None = None

    @property
    def standing(self) -> bool:
        """The car has not been set off yet."""
        return self.drove_on_at_s is None

    def update(self, env: Any, car_id: int, gap_m: float) -> None:
        """Take this step's gap (m) from the ego's front to the standing car `car_id`; set it off once the
        ego has waited."""
        snap = env.snapshot
        now = float(snap.time_s)
        self.min_gap_m = min(self.min_gap_m, gap_m)
        if self.reached_at_s is None and gap_m <= self.reached_gap_m:
            self.reached_at_s = now
            self.approach_speed_kmh = float(snap.ego_speed_ms) * 3.6
        waited = self.reached_at_s is not None and now - self.reached_at_s >= self.wait_s
        if waited or now >= self.release_by_s:
            env.sim.set_desired_speed(car_id, self.drive_on_ms)
            self.drove_on_at_s = now

    def outcome(self) -> dict[str, Any]:
        """When the ego came up and how fast, its closest gap while the car stood (about 0 or below: it ran
        into the car), and when the car drove on."""
        return {
            "reached_at_s": self.reached_at_s,
            "approach_speed_kmh": self.approach_speed_kmh,
            "min_gap_m": self.min_gap_m if self.min_gap_m != float("inf") else None,
            "drove_on_at_s": self.drove_on_at_s,
        }
