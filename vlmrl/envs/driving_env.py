"""DrivingEnv: the gymnasium environment over any World (embedded simulator or CARLA server).

The env owns routes, observations, the DrivingState and termination; the world only moves vehicles.
Training (default): random spawn-point pairs -> A* route; a finished route chains a new one from where
the ego is (no teleport); the episode is truncated once 3,000 m have been driven. Evaluation
(`eval_mode=True`): the map's 10 fixed routes in order; the episode ends at the route's end.

Termination (the paper, Sec. 5.1, and the reference): collision (a vehicle, or a static object /
leaving the drivable area); more than 3 m from the route's lane centre (training); slower than
1 km/h for 90 s; above `max_speed_kmh` if set (training; off by default, the paper has none);
the route's end (evaluation). Success = the final waypoint reached within 5 m. Reaching the distance
budget is a truncation (the task has no natural end there), and so is a stall with `stall_truncates`
(a training episode cut short to save steps, not failed); every other end is a termination.

Traffic lights (`traffic_lights`): `off` (default, the paper's setting: the agent does not consider
lights, the world keeps every light green); `observe` (the world cycles its lights, the BEV gains a
stop-line channel, and each red light the ego runs is counted once per episode in `info["red_lights_run"]`,
see `envs.lights`); `obey` (also ends the episode with Termination.RED_LIGHT on the first one).
Pedestrians (`pedestrians` N > 0): N walkers in the world (`World.set_pedestrians`), a pedestrian BEV
channel and walkers in the VLM frame; hitting one is a collision of kind PEDESTRIAN (it ends the
episode like any collision and outranks a vehicle hit on the same step). On the step of a vehicle
collision, `info["collision_manner"]` says how it happened (`core.collision_manner`: rear_end, angle, ...,
and whether the car hit stood).

Actions: (steer, throttle/brake) in [-1, 1]^2, values outside are clipped to the box; a NaN or
infinite action raises ValueError before anything moves (it would silently corrupt the world).
The env's own reward is `reward_fn(state)` when given, else 0: rewards are computed from
`info["state"]` by the reward room (or written back by the labeller).

Public surface beyond gymnasium's (for the autopilot, `vlmrl drive`, evaluators and benchmarks), all
read-only: `world`, `graph`, `snapshot` (the last WorldSnapshot), `route` (the RoutePlan being
driven), `route_pair` (its spawn indices), `route_tracker` (progress along it), `red_lights_run` (the
lights run red in the episode), `vlm_frame()`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from vlmrl.config import TRAFFIC_LIGHT_MODES
from vlmrl.core.collision_manner import collision_manner
from vlmrl.core.errors import UserError
from vlmrl.core.geometry import box_corners, to_ego_frame, wrap_angle
from vlmrl.core.graph import LaneGraph
from vlmrl.core.state import CollisionKind, DrivingState, Termination
from vlmrl.core.vocabulary import traffic_count
from vlmrl.core.world import VehicleControl, World, WorldSnapshot
from vlmrl.envs.eval_routes import eval_routes
from vlmrl.envs.lights import RedLightMonitor
from vlmrl.envs.route import N_WAYPOINTS, RouteTracker
from vlmrl.envs.spaces import action_space, observation_space, state_vector, waypoint_array
from vlmrl.maps import RoutePlan, plan_route
from vlmrl.render.bev import (
    BEV_SPEC,
    HISTORY_STEPS,
    ROUTE_BEHIND_POINTS,
    BevRenderer,
    VehicleHistory,
    Walkers,
)
from vlmrl.render.frame import FRAME_SPEC, FrameRenderer
from vlmrl.render.geometry import ViewSpec

MIN_ROUTE_M = 30.0  # shorter plans are redrawn
ROUTE_ATTEMPTS = 50
LATERAL_HISTORY = 30
FRONT_DISTANCE_CAP_M = 20.0
ROUTE_DRAW_AHEAD = 80  # waypoints ahead passed to the BEV (more than its reach)
# The order in which one step's collisions are reported: the gravest first (leaderboard penalties).
COLLISION_PRIORITY = (CollisionKind.PEDESTRIAN, CollisionKind.VEHICLE)


def population_std(values) -> float:
    """Standard deviation (ddof 0) of a short sequence of floats, without numpy's per-call overhead."""
    n = len(values)
    mean = sum(values) / n
    return math.sqrt(max(sum((v - mean) ** 2 for v in values) / n, 0.0))


def parse_action(action: Any) -> tuple[float, float]:
    """(steer, pedal) clipped to [-1, 1]; ValueError for a wrong shape, NaN or infinity."""
    values = np.asarray(action, dtype=np.float64).reshape(-1)
    if values.shape != (2,):
        raise ValueError(f"action must have 2 values (steer, throttle/brake), got shape {np.shape(action)}")
    steer, pedal = float(values[0]), float(values[1])
    if not (math.isfinite(steer) and math.isfinite(pedal)):
        raise ValueError(f"action must be finite, got {values.tolist()}")
    return min(max(steer, -1.0), 1.0), min(max(pedal, -1.0), 1.0)


class DrivingEnv(gym.Env):
    """Route-following driving in traffic; observation Dict(bev, state, waypoints), info["state"] a DrivingState."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        world: World,
        *,
        traffic: str | int = "regular",
        traffic_lights: str = "off",
        pedestrians: int = 0,
        eval_mode: bool = False,
        routes: str | None = None,
        seed: int | None = None,
        render_mode: str | None = None,
        max_distance_m: float = 3000.0,
        max_lateral_offset_m: float = 3.0,
        max_speed_kmh: float | None = None,
        stall_speed_kmh: float = 1.0,
        stall_time_s: float = 90.0,
        stall_truncates: bool = False,
        success_radius_m: float = 5.0,
        reward_fn: Callable[[DrivingState], float] | None = None,
        bev_spec: ViewSpec = BEV_SPEC,
        bev_coverage: bool = False,
        frame_spec: ViewSpec = FRAME_SPEC,
        bev_renderer: BevRenderer | None = None,
    ) -> None:
        """`bev_coverage` draws the BEV's vehicles and walkers by pixel coverage (`BevRenderer`'s `coverage`);
        `bev_renderer` replaces the default rasteriser for `bev_spec` (to change or instrument the BEV)."""
        if render_mode not in (None, "rgb_array"):
            raise UserError(f"unknown render_mode {render_mode!r}: use 'rgb_array' or leave it unset")
        if traffic_lights not in TRAFFIC_LIGHT_MODES:
            raise UserError(
                f"unknown traffic_lights {traffic_lights!r}: use one of {', '.join(TRAFFIC_LIGHT_MODES)}"
            )
        if isinstance(pedestrians, bool) or not isinstance(pedestrians, int) or pedestrians < 0:
            raise UserError(f"pedestrians must be a whole number >= 0, got {pedestrians!r}")
        routes = routes or ("eval" if eval_mode else "random")
        if routes not in ("eval", "random"):
            raise UserError(f"unknown route source {routes!r}: use 'eval' or 'random'")
        self.world = world
        self.n_vehicles = traffic_count(traffic)
        self.traffic_lights = traffic_lights
        self.n_pedestrians = pedestrians
        self.eval_mode = eval_mode
        self.route_source = routes
        self.render_mode = render_mode
        self.max_distance_m = max_distance_m
        self.max_lateral_offset_m = max_lateral_offset_m
        self.max_speed_kmh = max_speed_kmh
        self.stall_speed_kmh = stall_speed_kmh
        self.stall_steps = int(round(stall_time_s / world.dt))
        self.stall_truncates = stall_truncates
        self.success_radius_m = success_radius_m
        self.reward_fn = reward_fn
        self._bev = bev_renderer or BevRenderer(
            world.graph,
            bev_spec,
            stop_lines=traffic_lights != "off",
            pedestrians=pedestrians > 0,
            coverage=bev_coverage,
        )
        self._red_lights = RedLightMonitor(world.graph) if traffic_lights != "off" else None
        self._frame_renderer = FrameRenderer(world.graph, frame_spec)
        self._history = VehicleHistory()
        self.action_space = action_space()
        self.observation_space = observation_space(self._bev.shape, N_WAYPOINTS)
        if len(world.graph.spawn_points) < 2:
            raise UserError(
                f"map {world.graph.name!r} has fewer than two spawn points: no route can be planned"
            )
        self._pending_seed = seed  # used by the first reset() that is given no seed
        self._eval_cursor = 0
        self._world_traffic: int | None = None
        self._world_pedestrians = 0  # a world starts without walkers
        self._snapshot: WorldSnapshot | None = None
        self._tracker: RouteTracker | None = None
        self._plan: RoutePlan | None = None
        self._route_pair: tuple[int | None, int] | None = None
        self._frame: np.ndarray | None = None

    # ------------------------------------------------------------------ read-only surface
    @property
    def graph(self) -> LaneGraph:
        """The road network the world runs on."""
        return self.world.graph

    @property
    def snapshot(self) -> WorldSnapshot:
        """The world's state after the last reset() or step()."""
        if self._snapshot is None:
            raise RuntimeError("call reset() before reading the env's snapshot")
        return self._snapshot

    @property
    def route(self) -> RoutePlan:
        """The route being driven now (a chained route replaces it in training)."""
        if self._plan is None:
            raise RuntimeError("call reset() before reading the env's route")
        return self._plan

    @property
    def route_pair(self) -> tuple[int | None, int]:
        """(start, goal) spawn indices of the current route; start is None for a route chained mid-episode."""
        if self._route_pair is None:
            raise RuntimeError("call reset() before reading the env's route")
        return self._route_pair

    @property
    def route_tracker(self) -> RouteTracker:
        """The ego's projection onto the current route (progress, lateral offset, points ahead)."""
        if self._tracker is None:
            raise RuntimeError("call reset() before reading the env's route")
        return self._tracker

    # ------------------------------------------------------------------ episode control
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: re-seed the world, pick the first route, spawn the ego at its start."""
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        super().reset(seed=seed)
        options = options or {}
        if self._world_traffic != self.n_vehicles:  # before reset, which (re)spawns the traffic from its seed
            self.world.set_traffic(self.n_vehicles)
            self._world_traffic = self.n_vehicles
        if self._world_pedestrians != self.n_pedestrians:
            self.world.set_pedestrians(self.n_pedestrians)
            self._world_pedestrians = self.n_pedestrians
        self.world.reset(int(self.np_random.integers(2**31 - 1)))
        start, goal = self._first_route(options)
        self._start_route(plan_route(self.graph, start, goal), (start, goal))
        x, y, yaw_deg = self.graph.spawn_points[start]
        self.world.spawn_ego(float(x), float(y), float(yaw_deg))
        self._snapshot = snap = self.world.step(VehicleControl(0.0, 0.0, 1.0))
        self.route_tracker.update(np.asarray(snap.ego_xy, dtype=np.float64))
        self._history.clear()
        self._distance_m = 0.0
        self._routes_done = 0
        self._stalled_steps = 0
        self._steer_count = 0
        self._steer_sum = 0.0
        self._steer_sq_sum = 0.0
        self._prev_xy = np.array(snap.ego_xy, dtype=np.float64)
        self._red_lights_run: list[int] = []
        if self._red_lights is not None:
            self._red_lights.reset(self._prev_xy, float(snap.ego_yaw_rad), float(snap.ego_extent[0]))
        self._record(snap)
        self.state = self._driving_state(0.0, None, False, Termination.NONE, False)
        return self._observation(), self._info(done=False)

    def _first_route(self, options: dict) -> tuple[int, int]:
        """(start, goal) spawn indices: options["route"], the next eval route, or a random reachable pair."""
        if "route" in options:
            start, goal = (int(i) for i in options["route"])
            self.check_spawn_index(start, "start")
            self.check_spawn_index(goal, "goal")
            return start, goal
        if self.route_source == "eval":
            routes = eval_routes(self.graph)
            index = int(options.get("route_index", self._eval_cursor))
            if not 0 <= index < len(routes):
                raise UserError(
                    f"eval route index {index} out of range: map {self.graph.name!r} has 0..{len(routes) - 1}"
                )
            self._eval_cursor = (index + 1) % len(routes)
            return routes[index]
        n = len(self.graph.spawn_points)
        for _ in range(ROUTE_ATTEMPTS):
            start, goal = (int(i) for i in self.np_random.choice(n, 2, replace=False))
            try:
                if plan_route(self.graph, start, goal).length_m >= MIN_ROUTE_M:
                    return start, goal
            except UserError:
                continue
        raise UserError(
            f"map {self.graph.name!r}: found no route of at least {MIN_ROUTE_M:.0f} m between spawn points"
        )

    def check_spawn_index(self, index: int, role: str) -> None:
        """UserError unless `index` is one of the map's spawn points; `role` names it in the message."""
        n = len(self.graph.spawn_points)
        if not 0 <= index < n:
            raise UserError(
                f"{role} spawn point {index} is out of range: map {self.graph.name!r} has 0..{n - 1}"
            )

    def _start_route(self, plan: RoutePlan, pair: tuple[int | None, int]) -> None:
        self._plan = plan
        self._route_pair = pair
        self._tracker = RouteTracker(plan.waypoints, plan.yaw_rad)
        self._lateral_history: deque[float] = deque(maxlen=LATERAL_HISTORY)

    def _next_route(self) -> tuple[RoutePlan, int] | None:
        """A route from the ego's pose to a random spawn point (and its goal), or None if none was found."""
        snap = self.snapshot
        pose = (float(snap.ego_xy[0]), float(snap.ego_xy[1]), float(np.degrees(snap.ego_yaw_rad)))
        n = len(self.graph.spawn_points)
        for _ in range(ROUTE_ATTEMPTS):
            goal = int(self.np_random.integers(n))
            try:
                plan = plan_route(self.graph, pose, goal)
            except UserError:
                continue
            if plan.length_m >= MIN_ROUTE_M:
                return plan, goal
        return None

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        """Apply (steer, throttle/brake), advance the world one step, decide the episode's end."""
        steer_pedal = parse_action(action)
        if self._snapshot is None:
            raise RuntimeError("call reset() before step()")
        if int(self.state.termination) != Termination.NONE:  # stepping on would simulate a finished episode
            ended = Termination(int(self.state.termination)).name.lower()
            raise gym.error.ResetNeeded(f"the episode has ended ({ended}): call reset() before step()")
        distance_step, collision = self._advance(steer_pedal)
        ran_red = self._check_red_lights()
        speed_kmh = 3.6 * float(self.snapshot.ego_speed_ms)
        self._stalled_steps = self._stalled_steps + 1 if speed_kmh < self.stall_speed_kmh else 0
        termination = self._termination(collision, speed_kmh)
        if (
            ran_red
            and self.traffic_lights == "obey"
            and termination in (Termination.NONE, Termination.DISTANCE)
        ):
            termination = Termination.RED_LIGHT
        tracker = self.route_tracker
        success = tracker.finished and tracker.projection.distance_to_end_m <= self.success_radius_m
        chained = None
        if tracker.finished and termination == Termination.NONE:
            chained = self._next_route()
            if chained is None:  # nowhere left to drive: end as if the distance budget were spent
                termination = Termination.DISTANCE
        truncated = self._is_truncation(termination)
        self.state = self._driving_state(distance_step, collision, success, termination, truncated)
        if chained is not None:
            self._routes_done += 1
            plan, goal = chained
            self._start_route(plan, (None, goal))
            self.route_tracker.update(np.asarray(self.snapshot.ego_xy, dtype=np.float64))
        terminated = termination != Termination.NONE and not truncated
        reward = float(self.reward_fn(self.state)) if self.reward_fn is not None else 0.0
        return self._observation(), reward, terminated, truncated, self._info(done=terminated or truncated)

    def _advance(self, action: tuple[float, float]) -> tuple[float, tuple[int, float] | None]:
        """Step the world under the action; (metres driven on this step, this step's collision or None)."""
        steer, pedal = action
        control = VehicleControl(steer=steer, throttle=max(pedal, 0.0), brake=max(-pedal, 0.0))
        self._snapshot = snap = self.world.step(control)
        ego_xy = np.array(snap.ego_xy, dtype=np.float64)
        distance_step = math.hypot(ego_xy[0] - self._prev_xy[0], ego_xy[1] - self._prev_xy[1])
        self._prev_xy = ego_xy
        self._distance_m += distance_step
        collision = self._ego_collision(snap)
        self.route_tracker.update(ego_xy)
        self._record(snap)
        return distance_step, collision

    def _check_red_lights(self) -> bool:
        """Whether the ego ran a red light on this step not yet counted in the episode (lights off: never)."""
        if self._red_lights is None:
            return False
        snap = self.snapshot
        new = self._red_lights.update(
            np.asarray(snap.ego_xy, dtype=np.float64),
            float(snap.ego_yaw_rad),
            float(snap.ego_extent[0]),
            snap.signals,
        )
        self._red_lights_run.extend(new)
        return bool(new)

    @property
    def red_lights_run(self) -> list[int]:
        """The lights (signal indices) the ego ran red in this episode, in order; empty with lights off."""
        return list(self._red_lights_run)

    def _termination(self, collision: tuple[int, float] | None, speed_kmh: float) -> Termination:
        """Why the episode ends on this step, the first of the paper's reasons that holds; NONE while it goes on."""
        if collision is not None:
            return Termination.COLLISION
        if self._is_off_route():
            return Termination.OFF_ROUTE
        if self._is_too_fast(speed_kmh):
            return Termination.TOO_FAST
        if self._stalled_steps >= self.stall_steps:
            return Termination.STALLED
        if self.eval_mode and self.route_tracker.finished:
            return Termination.ROUTE_END
        if self._distance_m >= self.max_distance_m:
            return Termination.DISTANCE
        return Termination.NONE

    def _is_off_route(self) -> bool:
        """Training only: farther than max_lateral_offset_m from the route's lane centre."""
        offset = self.route_tracker.projection.lateral_offset_m
        return not self.eval_mode and abs(offset) > self.max_lateral_offset_m

    def _is_too_fast(self, speed_kmh: float) -> bool:
        """Training only, when max_speed_kmh is set: above it."""
        return not self.eval_mode and self.max_speed_kmh is not None and speed_kmh > self.max_speed_kmh

    def _is_truncation(self, termination: Termination) -> bool:
        """The distance budget is a truncation (the task has no natural end there), and so is a stall when
        `stall_truncates`; every other end terminates."""
        return termination == Termination.DISTANCE or (
            self.stall_truncates and termination == Termination.STALLED
        )

    def _ego_collision(self, snap: WorldSnapshot) -> tuple[int, float] | None:
        """(CollisionKind, ego speed km/h) of this step's collision, pedestrian then vehicle hits first;
        off-road counts as STATIC."""
        events = list(snap.collisions)
        if events:
            ranked = [e for kind in COLLISION_PRIORITY for e in events if int(e.other_kind) == kind]
            event = (ranked or events)[0]
            return int(event.other_kind), float(event.speed_kmh)
        if snap.off_road:
            return int(CollisionKind.STATIC), 3.6 * float(snap.ego_speed_ms)
        return None

    # ------------------------------------------------------------------ outputs
    def _record(self, snap: WorldSnapshot) -> None:
        """Update the per-step accumulators: vehicle history, steering statistics, lateral-offset window."""
        self._lateral_history.append(self.route_tracker.projection.lateral_offset_m)
        steer = float(snap.ego_control.steer)
        self._steer_count += 1
        self._steer_sum += steer
        self._steer_sq_sum += steer * steer
        self._actor_corners = box_corners(snap.actor_xy, snap.actor_yaw_rad, snap.actor_extent)
        self._ego_corners = box_corners(snap.ego_xy, snap.ego_yaw_rad, snap.ego_extent)[0]
        self._history.push(self._actor_corners)
        self._frame = None

    def _driving_state(
        self,
        distance_step: float,
        collision: tuple[int, float] | None,
        success: bool,
        termination: Termination,
        truncated: bool,
    ) -> DrivingState:
        """The DrivingState of the current step (fields 0-d arrays), as rewards and metrics read it."""
        snap = self.snapshot
        projection = self.route_tracker.projection
        control = snap.ego_control
        mean_steer = self._steer_sum / self._steer_count
        steer_var = max(self._steer_sq_sum / self._steer_count - mean_steer**2, 0.0)
        route_yaw = projection.route_yaw_rad
        velocity = np.asarray(snap.ego_velocity, dtype=np.float64)
        kind, speed_at_impact = collision if collision is not None else (int(CollisionKind.NONE), 0.0)
        return DrivingState(
            speed_kmh=np.asarray(3.6 * float(snap.ego_speed_ms)),
            longitudinal_speed_ms=np.asarray(
                float(velocity @ np.array([np.cos(route_yaw), np.sin(route_yaw)]))
            ),
            lateral_offset_m=np.asarray(projection.lateral_offset_m),
            lateral_offset_std_m=np.asarray(population_std(self._lateral_history)),
            heading_error_rad=np.asarray(float(wrap_angle(float(snap.ego_yaw_rad) - route_yaw))),
            steer=np.asarray(float(control.steer)),
            throttle=np.asarray(float(control.throttle)),
            brake=np.asarray(float(control.brake)),
            steer_std_episode=np.asarray(float(np.sqrt(steer_var))),
            front_distance_m=np.asarray(self._front_distance(snap)),
            collided=np.asarray(collision is not None),
            collision_kind=np.asarray(kind, dtype=np.int64),
            collision_speed_kmh=np.asarray(speed_at_impact),
            distance_step_m=np.asarray(distance_step),
            distance_driven_m=np.asarray(self._distance_m),
            route_progress=np.asarray(self.route_tracker.progress),
            routes_completed=np.asarray(self._routes_done + self.route_tracker.progress),
            success=np.asarray(success),
            terminal=np.asarray(termination != Termination.NONE and not truncated),
            termination=np.asarray(int(termination), dtype=np.int64),
        )

    def _front_distance(self, snap: WorldSnapshot) -> float:
        """Free distance ahead of the ego's front along its heading to the nearest vehicle (or walker) in its
        corridor (<= 20 m)."""
        xy, extent = snap.actor_xy, snap.actor_extent
        if len(snap.walker_ids):
            xy = np.concatenate([np.reshape(xy, (-1, 2)), snap.walker_xy])
            extent = np.concatenate([np.reshape(extent, (-1, 2)), snap.walker_extent])
        if len(xy) == 0:
            return FRONT_DISTANCE_CAP_M
        local = to_ego_frame(
            np.asarray(xy, dtype=np.float64), np.asarray(snap.ego_xy), float(snap.ego_yaw_rad)
        )
        extent = np.asarray(extent, dtype=np.float64)
        reach = np.max(extent, axis=1)
        ego_half_length, ego_half_width = (float(v) for v in snap.ego_extent)
        in_corridor = (np.abs(local[:, 1]) < ego_half_width + reach) & (local[:, 0] > 0)
        if not in_corridor.any():
            return FRONT_DISTANCE_CAP_M
        gap = np.min(local[in_corridor, 0] - reach[in_corridor]) - ego_half_length
        return min(max(float(gap), 0.0), FRONT_DISTANCE_CAP_M)

    def _observation(self) -> dict[str, np.ndarray]:
        snap = self.snapshot
        ego_xy = np.array(snap.ego_xy, dtype=np.float64)
        yaw = float(snap.ego_yaw_rad)
        vehicles = [self._history.back(k) for k in HISTORY_STEPS]
        bev = self._bev.render(
            ego_xy,
            yaw,
            self._ego_corners,
            self.route_tracker.window(ROUTE_BEHIND_POINTS, ROUTE_DRAW_AHEAD),
            vehicles,
            signal_states=snap.signals if self.traffic_lights != "off" else None,
            walkers=self._walkers(snap),
        )
        control = snap.ego_control
        return {
            "bev": bev,
            "state": state_vector(
                float(control.steer), float(control.throttle), float(control.brake), float(snap.ego_speed_ms)
            ),
            "waypoints": waypoint_array(to_ego_frame(self.route_tracker.ahead(N_WAYPOINTS), ego_xy, yaw)),
        }

    @staticmethod
    def _walkers(snap: WorldSnapshot) -> Walkers | None:
        """The snapshot's walkers for the renderers, None when it has none."""
        if len(snap.walker_ids) == 0:
            return None
        return Walkers(snap.walker_xy, snap.walker_yaw_rad, snap.walker_extent)

    def _info(self, done: bool) -> dict[str, Any]:
        info: dict[str, Any] = {"state": self.state}
        if bool(self.state.collided) and int(self.state.collision_kind) == CollisionKind.VEHICLE:
            info["collision_manner"] = collision_manner(self.snapshot)
        if self._red_lights is not None:
            info["red_lights_run"] = len(self._red_lights_run)
        if done:
            info["is_success"] = bool(self.state.success)
            info["termination"] = Termination(int(self.state.termination)).name.lower()
        return info

    def vlm_frame(self) -> np.ndarray:
        """The RGB top-down frame (H, W, 3) uint8 of the current step, for the VLM (computed once per step);
        the snapshot's speeds draw the vehicles' motion trails."""
        if self._frame is None:
            snap = self.snapshot
            self._frame = self._frame_renderer.render(
                np.asarray(snap.ego_xy, dtype=np.float64),
                float(snap.ego_yaw_rad),
                self._ego_corners,
                self._actor_corners,
                float(snap.ego_speed_ms),
                np.asarray(snap.actor_speed_ms, dtype=np.float64),
                walkers=self._walkers(snap),
            )
        return self._frame

    def render(self):
        """The VLM frame with render_mode 'rgb_array', else None (gymnasium's render)."""
        if self.render_mode == "rgb_array":
            return self.vlm_frame()
        return None

    def close(self) -> None:
        """Close the world (a CARLA world releases its server resources)."""
        self.world.close()
