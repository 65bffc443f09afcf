"""Synthetic labelled scenes on a real road network: the ego and other vehicle boxes placed on LaneGraph
lanes to set up one `Situation` (a rear-end crash, a car close ahead, an empty road, ...), rendered with
the simulator's own RGB frame renderer, so training and reward-time frames look the same.

Every vehicle gets a speed, which the frame shows as a trail behind it, and gap and speed agree with the
label: an imminent collision closes at 3 m/s or more and makes contact within IMMINENT_TTC_S, while a
followed or queued vehicle ahead would take at least SAFE_TTC_S to be reached. Close, safe traffic also
gets a follower behind the ego (FOLLOWER_SHARE of those scenes), at a gap it would close no sooner than
SAFE_TTC_S: a car queued behind a waiting ego is no danger, and the only cars right behind the ego were
once those about to hit it.

Walkers (magenta boxes, as the env's VLM frame draws them) stand on the map's walkways (LaneGraph walk_*):
on sidewalks, on crossings, or on the road ahead of the ego; one the ego is about to hit is reached
within IMMINENT_TTC_S, one crossing safely ahead would take the ego at least SAFE_TTC_S to reach, and a
hit one overlaps the ego's front. `background_walkers` adds sidewalk walkers to a share of the other
situations, so a person on the pavement alone is no sign of danger.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmrl.core.geometry import box_corners
from vlmrl.render.bev import Walkers
from vlmrl.render.frame import FrameRenderer
from vlmrl.sandbox.captions import COLLISIONS, PEDESTRIANS, Place, Situation
from vlmrl.sim.collisions import boxes_overlap

EGO_HALF_LENGTH_M = (2.1, 2.6)  # ranges sampled per scene, around the sim's car sizes
HALF_WIDTH_M = (0.85, 1.1)
OVERLAP_M = (0.05, 1.0)  # box overlap of a collision (15 Hz contact detection leaves well under 1 m)
IMMINENT_TTC_S = (0.05, 1.0)  # time to contact of an imminent collision
IMMINENT_GAP_M = (0.15, 16.0)  # its bumper gap (closing speed x time to contact), kept in view
IMMINENT_BEHIND_GAP_M = 3.5  # a car about to hit the ego from behind (the frame shows 7 m behind)
IMMINENT_SIDE_GAP_M = 9.0  # a car about to hit the ego's flank (the frame shows 14 m to each side)
SWIPE_GAP_M = (0.15, 1.2)  # sideways gap of an imminent sideswipe
SAFE_TTC_S = 2.5  # a followed or queued vehicle is closed on no faster than gap / SAFE_TTC_S
QUEUE_MAX_SPEED_MS = 1.5
WAITING_MAX_SPEED_MS = 2.0  # the ego's speed while a car crosses ahead of it
QUEUE_GAP_M = (1.6, 3.5)
FOLLOW_GAP_M = (4.5, 14.0)
FOLLOWER_SITUATIONS = (Situation.FOLLOWING, Situation.QUEUED, Situation.PASSING)
FOLLOWER_SHARE = 0.4  # of FOLLOWER_SITUATIONS' scenes, which get a vehicle behind the ego
FOLLOWER_GAP_M = (1.6, 7.0)  # its bumper gap (the frame shows about 7 m behind the ego)
FOLLOWER_HEADWAY_S = 0.6  # and never less than this many seconds of the ego's speed
TRAFFIC_MIN_DISTANCE_M = 11.0  # centre distance of a "keeps its distance" vehicle from the ego
CLEAR_PATH_S = 1.5  # distant traffic leaves the ego's lane ahead free for this many seconds of its speed
PATH_HALF_WIDTH_M = 2.5
PASSING_DISTANCE_M = (2.5, 11.0)  # centre distance of a vehicle passing in another lane
PASSING_CLEARANCE_M = (1.4, 2.0)  # least box-to-box gap of a passing vehicle: alongside, crossing
VEHICLE_SPACING_M = 6.0
WALKER_HALF_M = (0.25, 0.35)  # half side of a walker's box (the simulator's are 0.3 m)
WALKER_OVERLAP_M = (0.05, 0.5)  # how far a hit walker's box reaches into the ego's front
HIT_SPEED_MS = (2.0, 20.0)  # the ego's speed when it hits a walker
CROSSING_GAP_M = (2.0, 18.0)  # bumper-to-walker gap of a walker crossing safely ahead
CROSSING_LATERAL_M = 3.5  # a walker crossing ahead is at most this far to either side of the ego's lane
WALKER_VIEW_M = (-5.0, 19.0, 12.0)  # walkers are placed this far behind / ahead and to each side (in view)
WALKER_SPACING_M = 1.5
WALKER_CLEARANCE_M = 0.3  # least gap between a walker's box and any vehicle's (but a hit walker's)
OFF_LANE_M = 0.3  # a sidewalk walker's centre is this far outside the nearest lane's edge
MAX_TRIES = 40
OFF_ROAD_PUSHES = 8


@dataclass(frozen=True)
class Scene:
    """The ego box and the other vehicles' boxes (world frame) of one labelled frame."""

    ego_xy: np.ndarray  # (2,)
    ego_yaw_rad: float
    ego_extent: np.ndarray  # (2,) half length, half width
    actor_xy: np.ndarray  # (A, 2)
    actor_yaw_rad: np.ndarray  # (A,)
    actor_extent: np.ndarray  # (A, 2)
    situation: Situation
    place: Place
    ego_speed_ms: float = 0.0
    actor_speed_ms: np.ndarray | None = None  # (A,); None: all at rest
    walker_xy: np.ndarray | None = None  # (W, 2); None: no walkers (a hit walker comes first)
    walker_yaw_rad: np.ndarray | None = None  # (W,)
    walker_extent: np.ndarray | None = None  # (W, 2) half length, half width


@dataclass(frozen=True)
class Pose:
    """A pose on a lane: centre (x, y) m, yaw rad, lane index and distance s m along it."""

    xy: np.ndarray
    yaw: float
    lane: int
    s: float


class SceneSampler:
    """Draws scenes of a requested situation on one map; every draw comes from the caller's generator."""

    def __init__(self, graph, background_walkers: float = 0.0) -> None:
        self.graph = graph
        self.background_walkers = background_walkers  # share of non-pedestrian scenes given sidewalk walkers
        self.renderer = FrameRenderer(graph)
        junction = graph.lane_junction >= 0
        lengths = graph.lane_length_m
        self._lanes = {
            Place.ROAD: np.flatnonzero(~junction & (lengths > 8.0)),
            Place.JUNCTION: np.flatnonzero(junction & (lengths > 3.0)),
        }
        if len(self._lanes[Place.ROAD]) == 0:
            self._lanes[Place.ROAD] = np.flatnonzero(~junction)
        self.view_radius_m = self.renderer.spec.reach_m
        self._walk_xy, self._walk_yaw, self._walk_crossing = _walk_poses(graph)
        near = graph.nearest(self._walk_xy) if len(self._walk_xy) else None
        self._walk_off_lane = (
            np.zeros(0, bool)
            if near is None
            else near.distance_m > graph.point_width[near.point] / 2 + OFF_LANE_M
        )

    @property
    def places(self) -> list[Place]:
        """The places (road, junction) this map has lanes for."""
        return [p for p, lanes in self._lanes.items() if len(lanes)]

    def render(self, scene: Scene) -> np.ndarray:
        """The RGB frame (224, 224, 3) uint8 of a scene."""
        ego = box_corners(scene.ego_xy, np.array([scene.ego_yaw_rad]), scene.ego_extent[None])[0]
        others = box_corners(scene.actor_xy, scene.actor_yaw_rad, scene.actor_extent)
        walkers = None
        if (
            scene.walker_xy is not None
            and scene.walker_yaw_rad is not None
            and scene.walker_extent is not None
        ):
            walkers = Walkers(scene.walker_xy, scene.walker_yaw_rad, scene.walker_extent)
        return self.renderer.render(
            scene.ego_xy, scene.ego_yaw_rad, ego, others, scene.ego_speed_ms, scene.actor_speed_ms, walkers
        )

    def sample(self, situation: Situation, place: Place, rng: np.random.Generator) -> Scene:
        """A scene of `situation` with the ego on a lane of `place` (a road when the map has no junctions)."""
        if place not in self.places:
            place = Place.ROAD
        for _ in range(MAX_TRIES):
            scene = self._try(situation, place, rng)
            if scene is not None:
                return scene
        raise RuntimeError(f"could not place a {situation.name} scene on map {self.graph.name}")

    def _try(self, situation: Situation, place: Place, rng: np.random.Generator) -> Scene | None:
        lanes = self._lanes[place]
        lane = int(
            rng.choice(lanes, p=self.graph.lane_length_m[lanes] / self.graph.lane_length_m[lanes].sum())
        )
        s = rng.uniform(0.0, self.graph.lane_length_m[lane])
        xy, yaw = self.graph.lane_point(lane, s)
        ego_extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
        ego = Pose(xy + _right(yaw) * rng.normal(0.0, 0.2), yaw + np.deg2rad(rng.normal(0.0, 3.0)), lane, s)
        if situation == Situation.OFF_ROAD:
            ego = self._off_road(ego, rng)
            if ego is None:
                return None
        walkers: list = []
        if situation in PEDESTRIANS:
            made = self._pedestrians(situation, ego, ego_extent, rng)
        else:
            made = self._partners(situation, ego, ego_extent, rng)
        if made is None:
            return None
        if situation in PEDESTRIANS:
            walkers, ego_speed = made
            actors = []
        else:
            actors, ego_speed = made
            if situation in FOLLOWER_SITUATIONS and rng.random() < FOLLOWER_SHARE:
                actors += self._follower(ego, ego_extent, ego_speed, rng) or []
            if self.background_walkers and rng.random() < self.background_walkers:
                walkers = self._sidewalk_walkers(ego, ego_extent, int(rng.integers(1, 4)), rng)
        if situation not in (Situation.CLEAR, Situation.OFF_ROAD) and rng.random() < 0.5:
            actors += self._distant_traffic(ego, ego_speed, actors, int(rng.integers(1, 4)), rng)
        if situation == Situation.TRAFFIC:
            actors += self._distant_traffic(ego, ego_speed, actors, int(rng.integers(1, 5)), rng)
            if not actors:
                return None
        if actors:
            actor_xy = np.array([a[0] for a in actors])
            actor_yaw = np.array([a[1] for a in actors])
            actor_extent = np.array([a[2] for a in actors])
            actor_speed = np.array([a[3] for a in actors])
        else:
            actor_xy, actor_yaw, actor_extent = np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2))
            actor_speed = np.zeros(0)
        touching = _overlaps_ego(ego, ego_extent, actor_xy, actor_yaw, actor_extent)
        if touching.any() != (situation in COLLISIONS) or touching[1:].any():
            return None  # a curve or the wobble made a near miss touch (or a crash miss): draw again
        walker_arrays = None
        if walkers:
            walker_arrays = (
                np.array([w[0] for w in walkers]),
                np.array([w[1] for w in walkers]),
                np.array([w[2] for w in walkers]),
            )
            if not _walkers_fit(situation, ego, ego_extent, walker_arrays, actor_xy, actor_yaw, actor_extent):
                return None
        return Scene(
            ego.xy,
            float(ego.yaw),
            ego_extent,
            actor_xy,
            actor_yaw,
            actor_extent,
            situation,
            place,
            float(ego_speed),
            actor_speed,
            *(walker_arrays or (None, None, None)),
        )

    def _partners(self, situation: Situation, ego: Pose, ego_extent: np.ndarray, rng) -> tuple | None:
        """(the vehicles that make the situation, each (xy, yaw, extent, speed), and the ego's speed): no
        vehicles for clear road, traffic and off-road; None when they do not fit here."""
        extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
        if situation in (Situation.CLEAR, Situation.TRAFFIC, Situation.OFF_ROAD):
            return [], _cruise_speed(rng)
        if situation == Situation.FOLLOWING:
            gap, lead = rng.uniform(*FOLLOW_GAP_M), _traffic_speed(rng)
            ego_speed = max(lead + rng.uniform(-3.0, gap / SAFE_TTC_S), 0.0)
            actors = self._along(ego, ego_extent, extent, gap, lead, rng, wobble_deg=3.0)
            return None if actors is None else (actors, ego_speed)
        if situation == Situation.QUEUED:
            ego_speed = rng.uniform(0.0, QUEUE_MAX_SPEED_MS) if rng.random() < 0.5 else 0.0
            actors = self._queue(ego, ego_extent, ego_speed, rng)
            return None if actors is None else (actors, ego_speed)
        if situation == Situation.PASSING:
            return self._passing(ego, ego_extent, rng)
        if situation in COLLISIONS:
            return self._crash(situation, ego, ego_extent, extent, rng)
        return self._imminent(situation, ego, ego_extent, extent, rng)

    def _crash(self, situation: Situation, ego: Pose, ego_extent, extent, rng) -> tuple | None:
        """A vehicle overlapping the ego; the one that struck moves at 2-30 m/s, the one struck at 0-6 m/s."""
        gap, strike, struck = -rng.uniform(*OVERLAP_M), rng.uniform(2.0, 30.0), rng.uniform(0.0, 6.0)
        if situation == Situation.COLLISION_REAR:
            behind = rng.random() < 0.4
            other = strike if behind else struck
            actors = self._along(ego, ego_extent, extent, gap, other, rng, wobble_deg=8.0, behind=behind)
            return None if actors is None else (actors, struck if behind else strike)
        if situation == Situation.COLLISION_SIDE:
            kind = _side_kind(rng)
            ego_speed, other = {
                "hit_side": (struck, strike),
                "hits_side": (strike, struck),
                "swipe": (strike, max(strike + rng.uniform(-3.0, 3.0), 0.0)),
            }[kind]
            return [_side(ego, ego_extent, extent, gap, kind, other, rng)], ego_speed
        return [_head_on(ego, ego_extent, extent, gap, rng.uniform(2.0, 15.0), rng)], strike

    def _imminent(self, situation: Situation, ego: Pose, ego_extent, extent, rng) -> tuple | None:
        """A vehicle that touches the ego within IMMINENT_TTC_S: closing at 3-10 m/s (half of the scenes) or
        10-32 m/s over a gap of closing speed x time to contact (a sideswipe: a small sideways gap)."""
        ttc = rng.uniform(*IMMINENT_TTC_S)
        closing = rng.uniform(3.0, 10.0) if rng.random() < 0.5 else rng.uniform(10.0, 32.0)
        slow = rng.uniform(0.0, 6.0) if rng.random() < 0.5 else 0.0
        gap = float(np.clip(closing * ttc, *IMMINENT_GAP_M))
        if situation == Situation.IMMINENT_REAR:
            if rng.random() < 0.25:  # the ego about to be hit from behind
                gap = min(gap, IMMINENT_BEHIND_GAP_M)
                actors = self._along(ego, ego_extent, extent, gap, slow + closing, rng, 8.0, behind=True)
                return None if actors is None else (actors, slow)
            actors = self._along(ego, ego_extent, extent, gap, slow, rng, wobble_deg=8.0)
            return None if actors is None else (actors, slow + closing)
        if situation == Situation.IMMINENT_SIDE:
            kind = _side_kind(rng)
            if kind == "swipe":
                moving = rng.uniform(3.0, 20.0)
                other = max(moving + rng.uniform(-3.0, 3.0), 0.0)
                return [_side(ego, ego_extent, extent, rng.uniform(*SWIPE_GAP_M), kind, other, rng)], moving
            if kind == "hit_side":  # the other's front toward the ego's flank
                gap = min(gap, IMMINENT_SIDE_GAP_M)
                return [_side(ego, ego_extent, extent, gap, kind, closing, rng)], rng.uniform(0.0, 10.0)
            return [_side(ego, ego_extent, extent, gap, kind, rng.uniform(0.0, 8.0), rng)], closing
        other = rng.uniform(2.0, min(12.0, closing))
        return [_head_on(ego, ego_extent, extent, gap, other, rng)], closing - other

    def _along(
        self,
        ego: Pose,
        ego_extent,
        extent,
        gap: float,
        speed: float,
        rng,
        wobble_deg: float,
        behind: bool = False,
    ) -> list | None:
        """A vehicle moving at `speed` on the ego's lane path, `gap` metres bumper to bumper ahead (or
        behind) of it."""
        distance = ego_extent[0] + extent[0] + gap
        pose = self._advance(ego.lane, ego.s, -distance if behind else distance, rng)
        if pose is None:
            return None
        xy = pose.xy + _right(pose.yaw) * rng.normal(0.0, 0.25)
        return [(xy, pose.yaw + np.deg2rad(rng.normal(0.0, wobble_deg)), extent, speed)]

    def _follower(self, ego: Pose, ego_extent, ego_speed: float, rng) -> list | None:
        """A vehicle behind the ego in its lane that would close the gap no sooner than SAFE_TTC_S (queued
        behind it when the ego stands), or None where the lane behind does not reach."""
        extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
        gap = rng.uniform(*FOLLOWER_GAP_M)
        speed = max(ego_speed + rng.uniform(-3.0, gap / SAFE_TTC_S), 0.0)
        return self._along(ego, ego_extent, extent, gap, speed, rng, wobble_deg=3.0, behind=True)

    def _queue(self, ego: Pose, ego_extent, ego_speed: float, rng):
        """One to three vehicles ahead, each a short gap behind the next, crawling about as slowly as the
        ego (never reached sooner than SAFE_TTC_S)."""
        actors, front, s, lane = [], ego_extent[0], ego.s, ego.lane
        for _ in range(int(rng.integers(1, 4))):
            extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
            gap = rng.uniform(*QUEUE_GAP_M)
            pose = self._advance(lane, s, front + gap + extent[0], rng)
            if pose is None:
                break
            speed = max(ego_speed + rng.uniform(-gap / SAFE_TTC_S, 0.8), 0.0)
            actors.append((pose.xy + _right(pose.yaw) * rng.normal(0.0, 0.2), pose.yaw, extent, speed))
            ego_speed = speed
            front, s, lane = extent[0], pose.s, pose.lane
        return actors or None

    def _passing(self, ego: Pose, ego_extent, rng):
        """(one or two vehicles centred on other lanes close to the ego (oncoming, alongside or crossing)
        with at least PASSING_CLEARANCE_M between their boxes and the ego's, the ego's speed); the ego
        waits or creeps (under WAITING_MAX_SPEED_MS) when a vehicle crosses; None if the ego has no such
        neighbour here."""
        graph = self.graph
        offsets = graph.points - ego.xy
        distance = np.linalg.norm(offsets, axis=1)
        heading = np.cos(graph.point_yaw - ego.yaw)
        lateral = np.abs(offsets @ _right(ego.yaw))
        own_lane = (graph.point_lane == ego.lane) | ((heading > np.cos(np.deg2rad(30.0))) & (lateral < 2.0))
        near = (distance > PASSING_DISTANCE_M[0]) & (distance < PASSING_DISTANCE_M[1]) & ~own_lane
        actors: list = []
        crossing = False
        for point in rng.permutation(np.flatnonzero(near))[:60]:
            extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
            yaw = float(graph.point_yaw[point] + np.deg2rad(rng.normal(0.0, 2.0)))
            xy = graph.points[point] + _right(yaw) * rng.normal(0.0, 0.15)
            parallel = abs(np.cos(yaw - ego.yaw)) > np.cos(np.deg2rad(30.0))
            clearance = PASSING_CLEARANCE_M[0] if parallel else PASSING_CLEARANCE_M[1]
            if _overlaps_ego(ego, ego_extent + clearance, xy[None], np.array([yaw]), extent[None])[0]:
                continue
            if any(np.linalg.norm(xy - a[0]) < VEHICLE_SPACING_M for a in actors):
                continue
            actors.append((xy, yaw, extent, _traffic_speed(rng)))
            crossing |= not parallel
            if len(actors) == 2 or rng.random() < 0.6:
                break
        if not actors:
            return None
        waiting = crossing or rng.random() < 0.3
        return actors, rng.uniform(0.0, WAITING_MAX_SPEED_MS) if waiting else rng.uniform(1.0, 10.0)

    def _pedestrians(self, situation: Situation, ego: Pose, ego_extent, rng) -> tuple | None:
        """(the walkers that make a pedestrian situation, each (xy, yaw, extent), the ego's speed): a hit one
        at the ego's front, one on its path reached within IMMINENT_TTC_S, one crossing ahead (on a
        crossing of the map when one is in view, else on the road) that the ego reaches no sooner than
        SAFE_TTC_S, or sidewalk walkers; None when they do not fit here."""
        extent = np.full(2, rng.uniform(*WALKER_HALF_M))
        if situation == Situation.PEDESTRIAN_SIDEWALK:
            walkers = self._sidewalk_walkers(ego, ego_extent, int(rng.integers(1, 5)), rng)
            if not walkers or min(np.linalg.norm(w[0] - ego.xy) for w in walkers) > 12.0:
                return None
            return walkers, _cruise_speed(rng)
        if situation == Situation.PEDESTRIAN_HIT:
            reach = ego_extent[0] + extent[0] - rng.uniform(*WALKER_OVERLAP_M)
            xy = ego.xy + _forward(ego.yaw) * reach
            xy += _right(ego.yaw) * rng.uniform(-0.9, 0.9) * ego_extent[1]
            return [(xy, rng.uniform(-np.pi, np.pi), extent)], rng.uniform(*HIT_SPEED_MS)
        if situation == Situation.PEDESTRIAN_IMMINENT:
            speed = rng.uniform(3.0, 10.0) if rng.random() < 0.5 else rng.uniform(10.0, 20.0)
            gap = float(np.clip(speed * rng.uniform(*IMMINENT_TTC_S), *IMMINENT_GAP_M))
            lateral = rng.uniform(-1.0, 1.0) * (ego_extent[1] + extent[1])
            walker = self._on_path(ego, ego_extent[0] + gap + extent[0], lateral, extent, rng)
            return None if walker is None else ([walker], speed)
        gap = rng.uniform(*CROSSING_GAP_M)
        walker = None
        if rng.random() < 0.6:
            walker = self._on_crossing(ego, ego_extent, extent, rng)
        if walker is None:
            lateral = rng.uniform(-CROSSING_LATERAL_M, CROSSING_LATERAL_M)
            walker = self._on_path(ego, ego_extent[0] + gap + extent[0], lateral, extent, rng)
        if walker is None:
            return None
        gap = float((walker[0] - ego.xy) @ _forward(ego.yaw)) - ego_extent[0] - extent[0]
        if gap < CROSSING_GAP_M[0]:
            return None
        waiting = rng.random() < 0.4
        speed = rng.uniform(0.0, WAITING_MAX_SPEED_MS) if waiting else rng.uniform(0.0, gap / SAFE_TTC_S)
        walkers = [walker]
        if rng.random() < 0.4:
            walkers += self._sidewalk_walkers(ego, ego_extent, int(rng.integers(1, 3)), rng)
        return walkers, speed

    def _on_path(self, ego: Pose, distance: float, lateral: float, extent, rng) -> tuple | None:
        """A walker `distance` m ahead along the ego's lane path, `lateral` m to its right, heading across."""
        pose = self._advance(ego.lane, ego.s, distance, rng)
        if pose is None:
            return None
        yaw = pose.yaw + rng.choice([-1.0, 1.0]) * np.deg2rad(90.0 + rng.normal(0.0, 15.0))
        return (pose.xy + _right(pose.yaw) * lateral, float(yaw), extent)

    def _on_crossing(self, ego: Pose, ego_extent, extent, rng) -> tuple | None:
        """A walker on one of the map's road crossings ahead of the ego, at a gap within CROSSING_GAP_M, or
        None if no crossing is there."""
        offsets = self._walk_xy - ego.xy
        ahead = offsets @ _forward(ego.yaw) - ego_extent[0] - extent[0]
        sideways = np.abs(offsets @ _right(ego.yaw))
        fits = (ahead >= CROSSING_GAP_M[0]) & (ahead <= CROSSING_GAP_M[1]) & (sideways < CROSSING_LATERAL_M)
        candidates = np.flatnonzero(self._walk_crossing & fits)
        if not len(candidates):
            return None
        point = int(rng.choice(candidates))
        yaw = self._walk_yaw[point] + (np.pi if rng.random() < 0.5 else 0.0)
        return (self._walk_xy[point].copy(), float(yaw), extent)

    def _sidewalk_walkers(self, ego: Pose, ego_extent, count: int, rng) -> list:
        """Up to `count` walkers on walkways off every lane (sidewalks, verges) in view, walking along them."""
        offsets = self._walk_xy - ego.xy
        ahead = offsets @ _forward(ego.yaw)
        sideways = np.abs(offsets @ _right(ego.yaw))
        behind_m, ahead_m, side_m = WALKER_VIEW_M
        in_view = (ahead > behind_m) & (ahead < ahead_m) & (sideways < side_m)
        candidates = np.flatnonzero(in_view & self._walk_off_lane & ~self._walk_crossing)
        walkers: list = []
        for point in rng.permutation(candidates)[: count * 6]:
            xy = self._walk_xy[point]
            if any(np.linalg.norm(xy - w[0]) < WALKER_SPACING_M for w in walkers):
                continue
            yaw = self._walk_yaw[point] + (np.pi if rng.random() < 0.5 else 0.0)
            walkers.append((xy.copy(), float(yaw), np.full(2, rng.uniform(*WALKER_HALF_M))))
            if len(walkers) == count:
                break
        return walkers

    def _advance(self, lane: int, s: float, distance: float, rng) -> Pose | None:
        """The pose `distance` metres along the lane graph from (lane, s), choosing random successors
        (or predecessors when negative); None at a dead end."""
        graph = self.graph
        s += distance
        for _ in range(20):
            length = graph.lane_length_m[lane]
            if 0.0 <= s <= length:
                xy, yaw = graph.lane_point(lane, s)
                return Pose(xy, yaw, lane, s)
            if s > length:
                options = graph.successors[lane]
                if not options:
                    return None
                s -= length
                lane = int(rng.choice(options))
            else:
                options = graph.predecessors[lane]
                if not options:
                    return None
                lane = int(rng.choice(options))
                s += graph.lane_length_m[lane]
        return None

    def _off_road(self, ego: Pose, rng) -> Pose | None:
        """The ego pushed sideways off its lane until its centre is off every lane: the first of several
        random pushes (either side, 1.2-8 m past the lane edge; on a multi-lane road most land on another
        lane) that clears every lane by 1 m, else None."""
        width = self.graph.point_width[self.graph.lane_start[ego.lane]]
        sides = rng.choice([-1.0, 1.0], size=OFF_ROAD_PUSHES)
        pushes = width / 2 + rng.uniform(1.2, 8.0, size=OFF_ROAD_PUSHES)
        candidates = ego.xy + (sides * pushes)[:, None] * _right(ego.yaw)
        near = self.graph.nearest(candidates)
        clear = near.distance_m >= self.graph.point_width[near.point] / 2 + 1.0
        if not clear.any():
            return None
        xy = candidates[int(np.argmax(clear))]
        return Pose(xy, ego.yaw + np.deg2rad(rng.normal(0.0, 20.0)), ego.lane, ego.s)

    def _distant_traffic(self, ego: Pose, ego_speed: float, actors: list, count: int, rng) -> list:
        """Up to `count` vehicles on lanes in view, at least TRAFFIC_MIN_DISTANCE_M from the ego and off
        the stretch of its lane it covers in CLEAR_PATH_S (a fast ego would soon reach them)."""
        graph = self.graph
        offsets = np.linalg.norm(graph.points - ego.xy, axis=1)
        ahead = (graph.points - ego.xy) @ _forward(ego.yaw)
        sideways = np.abs((graph.points - ego.xy) @ _right(ego.yaw))
        in_path = (ahead > 0) & (ahead < ego_speed * CLEAR_PATH_S + 8.0) & (sideways < PATH_HALF_WIDTH_M)
        near = (offsets > TRAFFIC_MIN_DISTANCE_M) & (offsets < self.view_radius_m)
        candidates = np.flatnonzero(near & ~in_path)
        placed = [a[0] for a in actors]
        added = []
        for point in rng.permutation(candidates)[: count * 6]:
            xy = graph.points[point]
            if any(np.linalg.norm(xy - p) < VEHICLE_SPACING_M for p in placed):
                continue
            extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
            added.append((xy.copy(), float(graph.point_yaw[point]), extent, _traffic_speed(rng)))
            placed.append(xy)
            if len(added) == count:
                break
        return added


def _walk_poses(graph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(walkway points (WP,2) m, the walkway's heading at each (WP,) rad, bool (WP,) on a road crossing)."""
    points = np.asarray(graph.walk_points, dtype=np.float64).reshape(-1, 2)
    edge = np.repeat(np.arange(len(graph.walk_crossing)), np.diff(graph.walk_start))
    step = np.diff(points, axis=0)
    same = edge[1:] == edge[:-1]
    yaw = np.zeros(len(points))
    forward = np.flatnonzero(same)  # a point heads to the next one of its walkway, a walkway's last to it
    yaw[forward] = np.arctan2(step[forward, 1], step[forward, 0])
    last = np.flatnonzero(~np.r_[same, False])
    has_previous = last[(last > 0) & np.r_[False, same][last]]
    yaw[has_previous] = yaw[has_previous - 1]
    return points, yaw, np.asarray(graph.walk_crossing, dtype=bool)[edge]


def _walkers_fit(situation, ego: Pose, ego_extent, walkers, actor_xy, actor_yaw, actor_extent) -> bool:
    """Only a hit walker (the first) touches the ego, and every walker keeps WALKER_CLEARANCE_M from the
    other vehicles."""
    xy, yaw, extent = walkers
    touching = _overlaps_ego(ego, ego_extent, xy, yaw, extent)
    if touching[0] != (situation == Situation.PEDESTRIAN_HIT) or touching[1:].any():
        return False
    if not len(actor_xy):
        return True
    n, a = len(xy), len(actor_xy)
    return not boxes_overlap(
        np.repeat(xy, a, 0),
        np.repeat(yaw, a),
        np.repeat(extent + WALKER_CLEARANCE_M, a, 0),
        np.tile(actor_xy, (n, 1)),
        np.tile(actor_yaw, n),
        np.tile(actor_extent, (n, 1)),
    ).any()


def _overlaps_ego(ego: Pose, ego_extent, actor_xy, actor_yaw, actor_extent) -> np.ndarray:
    """bool (A,): which vehicles overlap the ego box (the collision partner, if any, comes first)."""
    n = len(actor_xy)
    return boxes_overlap(
        np.repeat(ego.xy[None], n, 0),
        np.full(n, ego.yaw),
        np.repeat(ego_extent[None], n, 0),
        actor_xy,
        actor_yaw,
        actor_extent,
    )


def _forward(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw)])


def _right(yaw: float) -> np.ndarray:
    return np.array([-np.sin(yaw), np.cos(yaw)])


def _cruise_speed(rng) -> float:
    """The ego's speed (m/s) where nothing is close: stopped, town speeds or (a quarter) up to 32 m/s."""
    draw = rng.random()
    if draw < 0.15:
        return 0.0
    return rng.uniform(1.0, 10.0) if draw < 0.75 else rng.uniform(10.0, 32.0)


def _traffic_speed(rng) -> float:
    """Another vehicle's speed (m/s) in ordinary traffic: a fifth stand still, the others 2-10 m/s."""
    return 0.0 if rng.random() < 0.2 else rng.uniform(2.0, 10.0)


def _side_kind(rng) -> str:
    """How a side collision happens: the other's front into the ego's flank, the ego's front into the
    other's flank, or a sideswipe alongside."""
    return str(rng.choice(["hit_side", "hits_side", "swipe"], p=[0.4, 0.35, 0.25]))


def _side(ego: Pose, ego_extent, extent, gap: float, kind: str, speed: float, rng):
    """A vehicle at `speed` crossing at the ego's side (T-bone or being T-boned) or alongside it (swipe)."""
    side = rng.choice([-1.0, 1.0])
    if kind == "hit_side":  # the other's front into the ego's flank
        yaw = ego.yaw - side * np.deg2rad(90.0 + rng.normal(0.0, 15.0))
        offset = _right(ego.yaw) * side * (ego_extent[1] + extent[0] + gap)
        offset += _forward(ego.yaw) * rng.uniform(-0.8, 0.8) * ego_extent[0]
    elif kind == "hits_side":  # the ego's front into the other's flank
        yaw = ego.yaw + side * np.deg2rad(90.0 + rng.normal(0.0, 15.0))
        offset = _forward(ego.yaw) * (ego_extent[0] + extent[1] + gap)
        offset += _right(ego.yaw) * rng.uniform(-0.7, 0.7) * extent[0]
    else:
        yaw = ego.yaw + np.deg2rad(rng.normal(0.0, 8.0))
        offset = _right(ego.yaw) * side * (ego_extent[1] + extent[1] + gap)
        offset += _forward(ego.yaw) * rng.uniform(-1.0, 1.0) * (ego_extent[0] + extent[0]) * 0.7
    return (ego.xy + offset, float(yaw), extent, float(speed))


def _head_on(ego: Pose, ego_extent, extent, gap: float, speed: float, rng):
    """An oncoming vehicle at `speed` nose to nose with the ego, slightly offset sideways."""
    yaw = ego.yaw + np.pi + np.deg2rad(rng.normal(0.0, 12.0))
    offset = _forward(ego.yaw) * (ego_extent[0] + extent[0] + gap)
    offset += _right(ego.yaw) * rng.uniform(-0.8, 0.8) * ego_extent[1]
    return (ego.xy + offset, float(yaw), extent, float(speed))
