"""ScenarioEnv: a DrivingEnv whose episodes are one scenario preset's, on the embedded simulator.

Each episode drives the route through one of the preset's spots (`options={"spot": i}`, else one drawn
from the env's seeded generator), with the preset's script run after every step; the episode ends as
an evaluation episode does (route end, collision, stall). At the end, `info["scenario"]` holds the
script's outcome (was the actor released, did the event happen).

For training (`env.training_scenario`), `eval_mode=False` and a `share` below 1: at each reset the env's
generator decides whether the episode runs the preset or is an ordinary training episode.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmrl.core.errors import UserError
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.scenarios.base import Scenario, Script, Spot
from vlmrl.sim.world import SimWorld

MIN_TIMING_SPEED_MS = 3.0  # scripts time a slower ego as if it drove this fast (it may speed up)


class ScenarioEnv(DrivingEnv):
    """A DrivingEnv on a SimWorld running one scenario preset in `share` of its episodes (all by default)."""

    def __init__(
        self,
        world: SimWorld,
        scenario: Scenario,
        *,
        share: float = 1.0,
        eval_mode: bool = True,
        **kwargs: Any,
    ) -> None:
        if not 0.0 < share <= 1.0:
            raise UserError(f"a scenario's share of episodes must be in (0, 1], got {share}")
        super().__init__(world, eval_mode=eval_mode, **kwargs)
        self.sim = world
        self.scenario = scenario
        self.share = share
        self.spots = scenario.spots(world.graph)
        self.spot_index = 0
        self._scripted = True
        self._script: Script | None = None

    @property
    def spot(self) -> Spot:
        """The spot of the current episode."""
        return self.spots[self.spot_index]

    def _first_route(self, options: dict) -> tuple[int, int]:
        """The route of the chosen spot: options["spot"], else one drawn from the env's generator; an
        ordinary episode's route in the other (1 - share) of the episodes."""
        self._scripted = self.share == 1.0 or "spot" in options or self.np_random.random() < self.share
        if not self._scripted:
            return super()._first_route(options)
        if "route" in options or "route_index" in options:
            raise UserError(
                f"scenario {self.scenario.name!r} drives its own routes: pick one with options['spot']"
            )
        index = options.get("spot")
        if index is None:
            index = int(self.np_random.integers(len(self.spots)))
        if not 0 <= int(index) < len(self.spots):
            raise UserError(
                f"scenario spot {index} out of range: {self.scenario.name!r} has 0..{len(self.spots) - 1} "
                f"on map {self.graph.name!r}"
            )
        self.spot_index = int(index)
        return self.spot.start, self.spot.goal

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """An episode at a spot: the env's reset, then the preset's script starts (not in an ordinary one)."""
        obs, info = super().reset(seed=seed, options=options)
        self._script = self.scenario.start(self, self.spot) if self._scripted else None
        return obs, info

    @property
    def scripted(self) -> bool:
        """Whether the current episode runs the preset (always, unless share is below 1)."""
        return self._script is not None

    def step(self, action):
        """The env's step, then the script's while the ego drives the spot's route (a route chained on in
        training is not the script's: it would measure against the wrong route); the outcome in
        info["scenario"] once a scripted episode ends."""
        obs, reward, terminated, truncated, info = super().step(action)
        if self._script is not None:
            if self.route_pair[0] is not None:
                self._script.update(self)
            if terminated or truncated:
                info["scenario"] = self.outcome()
        return obs, reward, terminated, truncated, info

    def outcome(self) -> dict[str, Any]:
        """The current episode's scenario name, spot and script outcome (JSON-ready)."""
        if self._script is None:
            raise RuntimeError("no scenario episode is running: call reset() (and check `scripted`) first")
        return {"scenario": self.scenario.name, "spot": self.spot_index, **self._script.outcome()}

    @property
    def ego_front_m(self) -> float:
        """m along the ego's route of its front bumper."""
        return self.route_tracker.projection.progress_m + float(self.snapshot.ego_extent[0])

    @property
    def timing_speed_ms(self) -> float:
        """The ego's speed for a script's release timing: its speed now, at least MIN_TIMING_SPEED_MS."""
        return max(float(self.snapshot.ego_speed_ms), MIN_TIMING_SPEED_MS)

    def route_yaw_rad_at(self, along_m: float) -> float:
        """Heading (rad) of the ego's route at its waypoint nearest to along_m metres along it."""
        return float(self.route.yaw_rad[int(np.argmin(np.abs(self._route_along_m() - along_m)))])

    def _route_along_m(self) -> np.ndarray:
        """(K,) m along the ego's route of each of its waypoints."""
        step = np.linalg.norm(np.diff(self.route.waypoints, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(step)])

    def route_position(self, xy: np.ndarray, near_m: float, reach_m: float) -> tuple[float, float]:
        """(m along the ego's route, lateral distance m) of a point, projected onto the route's waypoints
        within reach_m of near_m metres along it (for where a scripted actor is relative to the ego)."""
        plan = self.route
        along = self._route_along_m()
        window = np.flatnonzero(np.abs(along - near_m) <= reach_m)
        if not window.size:
            return float("nan"), float("inf")
        distance = np.linalg.norm(plan.waypoints[window] - np.asarray(xy)[None, :], axis=1)
        best = int(np.argmin(distance))
        return float(along[window[best]]), float(distance[best])
