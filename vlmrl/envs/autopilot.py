"""A reference driver for the ego: pure pursuit on the route, IDM speed, and yielding before junctions.

It reads the env's route and world snapshot (not the observation), so it is a privileged expert for
tests, demos and baselines. Speed: IDM toward a cruise speed lowered ahead of curves, following the
nearest vehicle on the route ahead. Junctions: the ego waits at the entry while a vehicle stands on, or
approaches, a connector whose path conflicts with the ego's (the embedded traffic grants crossings
first come, first served and never stops a vehicle already granted), then goes. Traffic lights (the
snapshot's signals; all green when a world does not simulate them): it stops at the stop line of a red
light, and of a yellow one it can still stop for comfortably, and goes on green. Walkers: one standing
in its path ahead, or about to step into it within WALKER_HORIZON_S, is a standing obstacle to stop behind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmrl.core.geometry import wrap_angle
from vlmrl.core.graph import LaneGraph
from vlmrl.core.world import EgoParams, SignalState
from vlmrl.envs.route import RouteTracker
from vlmrl.maps import RoutePlan

CURVE_WINDOW_M = 2.0
CROSSING_CLEARANCE_M = 3.0  # paths closer than this cross (two half widths plus a margin)
QUEUE_HEAD_M = 8.0  # a stopped vehicle this close to a conflicting junction may be granted any moment
WALKER_HORIZON_S = 1.5  # a walker's position this far ahead (straight on at its speed) counts as in the path


@dataclass(frozen=True)
class AutopilotParams:
    """The driver's own tuning (speeds, lookahead, IDM gains, junction patience); the car's come from the world."""

    cruise_kmh: float = 25.0
    max_lateral_accel_ms2: float = 2.0  # curve speed = sqrt(a_lat / curvature)
    lookahead_min_m: float = 3.5  # pure pursuit lookahead = clip(min + gain * v, min, max)
    lookahead_gain_s: float = 0.45
    lookahead_max_m: float = 10.0
    idm_accel_ms2: float = 2.0
    idm_decel_ms2: float = 3.0
    time_headway_s: float = 1.2
    jam_gap_m: float = 3.0
    path_margin_m: float = 0.4  # extra half-width of the ego's corridor when looking for vehicles on the path
    look_ahead_m: float = 40.0  # how far along the route vehicles and curves are considered
    junction_watch_m: float = (
        40.0  # vehicles this close (along their lane) to a conflicting connector are waited for
    )
    stop_line_margin_m: float = 1.0  # the ego stops this far before a junction it must wait at
    queue_patience_s: float = (
        8.0  # after waiting this long, vehicles standing at other entries no longer hold it
    )
    yellow_stop_decel_ms2: float = 3.5  # it stops for a yellow light when it can with at most this braking
    walker_margin_m: float = 0.8  # extra half-width of the ego's corridor when looking for walkers in it


class Autopilot:
    """Callable policy: `autopilot(env) -> action` for a DrivingEnv (or a wrapper of one).

    The car's own parameters (wheelbase, steering lock, pedal gains, resistances, the world's steering
    filter) are read from the env's world on every call, so the autopilot stays in tune with the car.
    """

    def __init__(self, params: AutopilotParams | None = None) -> None:
        self.params = params or AutopilotParams()
        self._graph: LaneGraph | None = None
        self._plan: RoutePlan | None = None
        self._waiting_since: float | None = None

    def __call__(self, env) -> np.ndarray:
        core = env.unwrapped
        if core.graph is not self._graph:
            self._prepare_graph(core.graph)
        if core.route is not self._plan:
            self._prepare_route(core.route)
        car, smoothing = core.world.ego_params, core.world.steer_smoothing
        snap = core.snapshot
        tracker = core.route_tracker
        speed = float(snap.ego_speed_ms)
        ego_xy = np.asarray(snap.ego_xy, dtype=np.float64)
        yaw = float(snap.ego_yaw_rad)
        steer = self._steer(car, smoothing, tracker, ego_xy, yaw, speed, float(snap.ego_control.steer))
        accel = self._accel(snap, tracker.projection.progress_m, ego_xy, yaw, speed)
        if accel >= 0.0:
            resist = car.rolling_decel_ms2 + car.drag_per_ms2 * speed * speed
            pedal = (accel + resist) / (car.max_accel_ms2 * max(1.0 - speed / car.top_speed_ms, 0.2))
        else:
            pedal = accel / car.max_brake_ms2
        return np.array([steer, np.clip(pedal, -1.0, 1.0)], dtype=np.float32)

    # ------------------------------------------------------------------ per map / per route tables
    def _prepare_graph(self, graph: LaneGraph) -> None:
        self._graph = graph
        n = graph.n_lanes
        self._conflict = np.zeros((n, n), dtype=bool)
        if len(graph.conflicts):
            self._conflict[graph.conflicts[:, 0], graph.conflicts[:, 1]] = True
            self._conflict[graph.conflicts[:, 1], graph.conflicts[:, 0]] = True
        self._is_connector = np.asarray(graph.lane_junction) >= 0
        self._lane_signal = np.full(n, -1, dtype=np.int64)  # the light governing entry to each lane, -1: none
        self._lane_signal[graph.signal_lanes[:, 1]] = graph.signal_lanes[:, 0]

    def _prepare_route(self, plan: RoutePlan) -> None:
        """Curve speed limit and connector entries along the new route."""
        self._plan = plan
        xy = plan.waypoints
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        self._route_s = np.concatenate([[0.0], np.cumsum(seg)])
        yaw = np.unwrap(plan.yaw_rad)
        s = self._route_s
        ahead = np.interp(s + CURVE_WINDOW_M, s, yaw)
        behind = np.interp(s - CURVE_WINDOW_M, s, yaw)
        span = np.interp(s + CURVE_WINDOW_M, s, s) - np.interp(s - CURVE_WINDOW_M, s, s)
        curvature = np.abs(ahead - behind) / np.maximum(span, 0.5)
        cruise = self.params.cruise_kmh / 3.6
        self._curve_speed = np.minimum(
            np.sqrt(self.params.max_lateral_accel_ms2 / np.maximum(curvature, 1e-6)), cruise
        )
        on_connector = self._is_connector[plan.lanes]
        entries = np.flatnonzero(on_connector & ~np.concatenate([[False], on_connector[:-1]]))
        self._crossings = []
        for first in entries:
            last = first
            while last + 1 < len(on_connector) and on_connector[last + 1]:
                last += 1
            lanes = np.unique(plan.lanes[first : last + 1])
            self._crossings.append((float(s[first]), float(s[last]), lanes, xy[first : last + 1]))
        self._lights = [  # (route s of the stop line, signal index) of each junction entry a light governs
            (float(s[first]), int(self._lane_signal[plan.lanes[first]]))
            for first in entries
            if self._lane_signal[plan.lanes[first]] >= 0
        ]

    # ------------------------------------------------------------------ steering
    def _steer(
        self,
        car: EgoParams,
        smoothing: float,
        tracker: RouteTracker,
        ego_xy: np.ndarray,
        yaw: float,
        speed: float,
        applied: float,
    ) -> float:
        """Pure pursuit toward the route point one lookahead ahead, through the world's steering filter."""
        p = self.params
        rear = ego_xy - car.centre_offset_m * np.array([np.cos(yaw), np.sin(yaw)])
        lookahead = float(
            np.clip(p.lookahead_min_m + p.lookahead_gain_s * speed, p.lookahead_min_m, p.lookahead_max_m)
        )
        target = tracker.point_at(lookahead)
        to_target = target - rear
        alpha = wrap_angle(np.arctan2(to_target[1], to_target[0]) - yaw)
        distance = max(float(np.linalg.norm(to_target)), 1.0)
        wheel = np.arctan(2.0 * car.wheelbase_m * np.sin(alpha) / distance)
        desired = float(np.clip(wheel / np.radians(car.max_steer_deg), -1.0, 1.0))
        command = (desired - smoothing * applied) / (1.0 - smoothing)
        return float(np.clip(command, -1.0, 1.0))

    # ------------------------------------------------------------------ speed
    def _accel(self, snap, progress_m: float, ego_xy: np.ndarray, yaw: float, speed: float) -> float:
        p = self.params
        s = self._route_s
        window = (s >= progress_m) & (s <= progress_m + p.look_ahead_m)
        reachable = np.sqrt(self._curve_speed[window] ** 2 + 2.0 * p.idm_decel_ms2 * (s[window] - progress_m))
        desired = float(min(reachable.min(), p.cruise_kmh / 3.6)) if window.any() else p.cruise_kmh / 3.6
        gap, lead_speed = self._leader(snap, progress_m, window)
        walker_gap = self._walker_gap(snap, progress_m, window)
        if walker_gap < gap:
            gap, lead_speed = walker_gap, 0.0
        half_length = float(snap.ego_extent[0])
        for line in (self._stop_line(snap, progress_m), self._light_line(snap, progress_m, speed)):
            if line is not None and line - half_length < gap:
                gap, lead_speed = line - half_length, 0.0
        free = 1.0 - (speed / max(desired, 0.1)) ** 4
        if not np.isfinite(gap):
            return p.idm_accel_ms2 * free
        root = 2.0 * np.sqrt(p.idm_accel_ms2 * p.idm_decel_ms2)
        wanted = p.jam_gap_m + max(0.0, speed * p.time_headway_s + speed * (speed - lead_speed) / root)
        return p.idm_accel_ms2 * (free - (wanted / max(gap, 0.1)) ** 2)

    def _leader(self, snap, progress_m: float, window: np.ndarray) -> tuple[float, float]:
        """Bumper gap (m, along the route) and speed of the nearest vehicle standing on the route ahead."""
        if len(snap.actor_xy) == 0 or not window.any():
            return np.inf, 0.0
        assert self._plan is not None  # set by __call__ before any step
        route = self._plan.waypoints[window]
        route_s = self._route_s[window]
        actors = np.asarray(snap.actor_xy, dtype=np.float64)
        extent = np.asarray(snap.actor_extent, dtype=np.float64)
        near = (
            np.linalg.norm(actors - np.asarray(snap.ego_xy)[None], axis=1) < self.params.look_ahead_m + 10.0
        )
        if not near.any():
            return np.inf, 0.0
        idx = np.flatnonzero(near)
        dist = np.linalg.norm(actors[idx, None, :] - route[None, :, :], axis=2)  # (A, W)
        closest = np.argmin(dist, axis=1)
        lateral = dist[np.arange(len(idx)), closest]
        corridor = float(snap.ego_extent[1]) + extent[idx, 1] + self.params.path_margin_m
        on_path = lateral < corridor + 0.5 * extent[idx, 0] * (
            lateral > corridor
        )  # crossing boxes reach further
        on_path &= route_s[closest] > progress_m
        if not on_path.any():
            return np.inf, 0.0
        gaps = route_s[closest] - progress_m - extent[idx, 0] - float(snap.ego_extent[0])
        gaps = np.where(on_path, gaps, np.inf)
        k = int(np.argmin(gaps))
        yaw_rel = np.asarray(snap.actor_yaw_rad)[idx[k]] - self._plan.yaw_rad[window][closest[k]]
        lead_speed = max(float(np.asarray(snap.actor_speed_ms)[idx[k]] * np.cos(yaw_rel)), 0.0)
        return max(float(gaps[k]), 0.0), lead_speed

    def _walker_gap(self, snap, progress_m: float, window: np.ndarray) -> float:
        """Bumper gap (m, along the route) to the nearest walker in the ego's path ahead of its front, now or
        within WALKER_HORIZON_S at its speed; inf when there is none (a walker beside the car waits for it
        to pass, and the car's own width never sweeps over it)."""
        if len(snap.walker_ids) == 0 or not window.any():
            return np.inf
        assert self._plan is not None  # set by __call__ before any step
        xy = np.asarray(snap.walker_xy, dtype=np.float64)
        yaw = np.asarray(snap.walker_yaw_rad, dtype=np.float64)
        reach = WALKER_HORIZON_S * np.asarray(snap.walker_speed_ms, dtype=np.float64)
        later = xy + reach[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        extent = np.asarray(snap.walker_extent, dtype=np.float64)
        route, route_s = self._plan.waypoints[window], self._route_s[window]
        corridor = float(snap.ego_extent[1]) + extent[:, 1] + self.params.walker_margin_m
        gap = np.inf
        for where in (xy, later):
            dist = np.linalg.norm(where[:, None, :] - route[None, :, :], axis=2)  # (W, K)
            closest = np.argmin(dist, axis=1)
            ahead = route_s[closest]
            beyond_front = ahead > progress_m + float(snap.ego_extent[0])  # one beside the car waits for it
            inside = (dist[np.arange(len(where)), closest] < corridor) & beyond_front
            if inside.any():
                gaps = ahead[inside] - progress_m - extent[inside, 0] - float(snap.ego_extent[0])
                gap = min(gap, max(float(gaps.min()), 0.0))
        return gap

    def _light_line(self, snap, progress_m: float, speed: float) -> float | None:
        """Route distance from the ego's centre to the stop line of the next light ahead when it must stop
        there (red; yellow while it can stop with yellow_stop_decel_ms2), or None."""
        p = self.params
        front = progress_m + float(snap.ego_extent[0])
        for start, signal in self._lights:
            if front > start - 0.5:  # at or past this line: committed
                continue
            if start - front > p.look_ahead_m:
                return None
            state = int(snap.signals[signal])
            room = start - front - p.stop_line_margin_m
            can_stop = speed * speed <= 2.0 * p.yellow_stop_decel_ms2 * max(room, 0.0)
            if state == SignalState.RED or (state == SignalState.YELLOW and can_stop):
                return start - progress_m - p.stop_line_margin_m
            return None
        return None

    def _stop_line(self, snap, progress_m: float) -> float | None:
        """Route distance from the ego's centre to the next junction entry it must wait at, or None."""
        p = self.params
        for start, stop, lanes, path in self._crossings:
            if stop < progress_m:
                continue
            front = progress_m + float(snap.ego_extent[0])
            if start - front > p.look_ahead_m:
                return None
            if front > start - 0.5:  # already entering or inside: committed
                return None
            stopped_at_line = (
                float(snap.ego_speed_ms) < 0.3 and start - front < p.stop_line_margin_m + p.jam_gap_m + 2.0
            )
            if not stopped_at_line:
                self._waiting_since = None
            elif self._waiting_since is None:
                self._waiting_since = float(snap.time_s)
            patient = self._waiting_since is None or snap.time_s - self._waiting_since < p.queue_patience_s
            if self._crossing_busy(snap, lanes, path, queue_heads=patient):
                return start - progress_m - p.stop_line_margin_m
            return None
        return None

    def _crossing_busy(self, snap, lanes: np.ndarray, path: np.ndarray, queue_heads: bool) -> bool:
        """Whether a vehicle is about to take a connector conflicting with the ego's `lanes`, or is on one and
        has yet to clear the ego's `path` through the junction (one already past it does not block).
        `queue_heads`: also wait for vehicles standing at a conflicting entry (they may go any moment).
        A vehicle before a connector whose light is red is no threat: background vehicles obey lights."""
        if len(snap.actor_xy) == 0:
            return False
        conflicting = self._conflict[lanes].any(axis=0)
        graph = self._graph
        assert graph is not None  # set by __call__ before any step
        found = graph.nearest(np.asarray(snap.actor_xy, dtype=np.float64), np.asarray(snap.actor_yaw_rad))
        moving = np.asarray(snap.actor_speed_ms) > 0.3
        for lane, s, is_moving, extent in zip(found.lane, found.s, moving, snap.actor_extent, strict=True):
            if conflicting[lane]:
                if self._still_crossing(lane, s - float(extent[0]), path):
                    return True
                continue
            remaining = graph.lane_length_m[lane] - s
            if remaining > (self.params.junction_watch_m if is_moving else QUEUE_HEAD_M * queue_heads):
                continue
            if any(conflicting[nxt] and not self._held_by_red(snap, nxt) for nxt in graph.successors[lane]):
                return True
        return False

    def _held_by_red(self, snap, connector: int) -> bool:
        """Whether a red light governs entering `connector` now: vehicles before it stop (they obey)."""
        signal = int(self._lane_signal[connector])
        return signal >= 0 and int(snap.signals[signal]) == SignalState.RED

    def _still_crossing(self, lane: int, rear_s: float, path: np.ndarray) -> bool:
        """Whether the rest of `lane` from `rear_s` (a vehicle's rear) comes within CROSSING_CLEARANCE_M of `path`."""
        graph = self._graph
        assert graph is not None  # set by __call__ before any step
        lo, hi = graph.lane_start[lane], graph.lane_start[lane + 1]
        rest = graph.points[lo:hi][graph.point_s[lo:hi] >= rear_s - 1.0]
        if len(rest) == 0:
            return False
        gaps = np.linalg.norm(rest[:, None, :] - path[None, :, :], axis=2)
        return bool(gaps.min() < CROSSING_CLEARANCE_M)
