"""Synthetic labelled scenes on a real road network: the ego and other vehicle boxes placed on LaneGraph
lanes to set up one `Situation` (a rear-end crash, a car close ahead, an empty road, ...), rendered with
the simulator's own RGB frame renderer, so training and reward-time frames look the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlmrl.core.geometry import box_corners
from vlmrl.render.frame import FrameRenderer
from vlmrl.sandbox.captions import COLLISIONS, IMMINENT, Place, Situation
from vlmrl.sim.collisions import boxes_overlap

EGO_HALF_LENGTH_M = (2.1, 2.6)  # ranges sampled per scene, around the sim's car sizes
HALF_WIDTH_M = (0.85, 1.1)
OVERLAP_M = (0.05, 1.0)  # box overlap of a collision (15 Hz contact detection leaves well under 1 m)
IMMINENT_GAP_M = (0.15, 1.2)
QUEUE_GAP_M = (1.6, 3.5)
FOLLOW_GAP_M = (4.5, 14.0)
TRAFFIC_MIN_DISTANCE_M = 11.0  # centre distance of a "keeps its distance" vehicle from the ego
PASSING_DISTANCE_M = (2.5, 11.0)  # centre distance of a vehicle passing in another lane
PASSING_CLEARANCE_M = (1.4, 2.0)  # least box-to-box gap of a passing vehicle: alongside, crossing
VEHICLE_SPACING_M = 6.0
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


@dataclass(frozen=True)
class Pose:
    """A pose on a lane: centre (x, y) m, yaw rad, lane index and distance s m along it."""

    xy: np.ndarray
    yaw: float
    lane: int
    s: float


class SceneSampler:
    """Draws scenes of a requested situation on one map; every draw comes from the caller's generator."""

    def __init__(self, graph) -> None:
        self.graph = graph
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

    @property
    def places(self) -> list[Place]:
        """The places (road, junction) this map has lanes for."""
        return [p for p, lanes in self._lanes.items() if len(lanes)]

    def render(self, scene: Scene) -> np.ndarray:
        """The RGB frame (224, 224, 3) uint8 of a scene."""
        ego = box_corners(scene.ego_xy, np.array([scene.ego_yaw_rad]), scene.ego_extent[None])[0]
        others = box_corners(scene.actor_xy, scene.actor_yaw_rad, scene.actor_extent)
        return self.renderer.render(scene.ego_xy, scene.ego_yaw_rad, ego, others)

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
        actors = self._partners(situation, ego, ego_extent, rng)
        if actors is None:
            return None
        if situation not in (Situation.CLEAR, Situation.OFF_ROAD) and rng.random() < 0.5:
            actors += self._distant_traffic(ego, actors, int(rng.integers(1, 4)), rng)
        if situation == Situation.TRAFFIC:
            actors += self._distant_traffic(ego, actors, int(rng.integers(1, 5)), rng)
            if not actors:
                return None
        if actors:
            actor_xy = np.array([a[0] for a in actors])
            actor_yaw = np.array([a[1] for a in actors])
            actor_extent = np.array([a[2] for a in actors])
        else:
            actor_xy, actor_yaw, actor_extent = np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2))
        touching = _overlaps_ego(ego, ego_extent, actor_xy, actor_yaw, actor_extent)
        if touching.any() != (situation in COLLISIONS) or touching[1:].any():
            return None  # a curve or the wobble made a near miss touch (or a crash miss): draw again
        return Scene(ego.xy, float(ego.yaw), ego_extent, actor_xy, actor_yaw, actor_extent, situation, place)

    def _partners(self, situation: Situation, ego: Pose, ego_extent: np.ndarray, rng) -> list | None:
        """The vehicles that make the situation (an empty list for clear road, traffic and off-road)."""
        extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
        if situation in (Situation.CLEAR, Situation.TRAFFIC, Situation.OFF_ROAD):
            return []
        if situation == Situation.FOLLOWING:
            return self._along(ego, ego_extent, extent, rng.uniform(*FOLLOW_GAP_M), rng, wobble_deg=3.0)
        if situation == Situation.QUEUED:
            return self._queue(ego, ego_extent, rng)
        if situation == Situation.PASSING:
            return self._passing(ego, ego_extent, rng)
        gap = rng.uniform(*IMMINENT_GAP_M) if situation in IMMINENT else -rng.uniform(*OVERLAP_M)
        if situation in (Situation.COLLISION_REAR, Situation.IMMINENT_REAR):
            behind = rng.random() < (0.4 if situation == Situation.COLLISION_REAR else 0.25)
            return self._along(ego, ego_extent, extent, gap, rng, wobble_deg=8.0, behind=behind)
        if situation in (Situation.COLLISION_SIDE, Situation.IMMINENT_SIDE):
            return [_side(ego, ego_extent, extent, gap, rng)]
        return [_head_on(ego, ego_extent, extent, gap, rng)]

    def _along(self, ego: Pose, ego_extent, extent, gap: float, rng, wobble_deg: float, behind: bool = False):
        """A vehicle on the ego's lane path, `gap` metres bumper to bumper ahead (or behind) of it."""
        distance = ego_extent[0] + extent[0] + gap
        pose = self._advance(ego.lane, ego.s, -distance if behind else distance, rng)
        if pose is None:
            return None
        xy = pose.xy + _right(pose.yaw) * rng.normal(0.0, 0.25)
        return [(xy, pose.yaw + np.deg2rad(rng.normal(0.0, wobble_deg)), extent)]

    def _queue(self, ego: Pose, ego_extent, rng):
        """One to three vehicles ahead, each a short gap behind the next."""
        actors, front, s, lane = [], ego_extent[0], ego.s, ego.lane
        for _ in range(int(rng.integers(1, 4))):
            extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
            pose = self._advance(lane, s, front + rng.uniform(*QUEUE_GAP_M) + extent[0], rng)
            if pose is None:
                break
            actors.append((pose.xy + _right(pose.yaw) * rng.normal(0.0, 0.2), pose.yaw, extent))
            front, s, lane = extent[0], pose.s, pose.lane
        return actors or None

    def _passing(self, ego: Pose, ego_extent, rng):
        """One or two vehicles centred on other lanes close to the ego (oncoming, alongside or crossing)
        with at least PASSING_CLEARANCE_M between their boxes and the ego's; None if the ego has no
        such neighbour here."""
        graph = self.graph
        offsets = graph.points - ego.xy
        distance = np.linalg.norm(offsets, axis=1)
        heading = np.cos(graph.point_yaw - ego.yaw)
        lateral = np.abs(offsets @ _right(ego.yaw))
        own_lane = (graph.point_lane == ego.lane) | ((heading > np.cos(np.deg2rad(30.0))) & (lateral < 2.0))
        near = (distance > PASSING_DISTANCE_M[0]) & (distance < PASSING_DISTANCE_M[1]) & ~own_lane
        actors: list = []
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
            actors.append((xy, yaw, extent))
            if len(actors) == 2 or rng.random() < 0.6:
                break
        return actors or None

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

    def _distant_traffic(self, ego: Pose, actors: list, count: int, rng) -> list:
        """Up to `count` vehicles on lanes in view but at least TRAFFIC_MIN_DISTANCE_M from the ego."""
        graph = self.graph
        offsets = np.linalg.norm(graph.points - ego.xy, axis=1)
        candidates = np.flatnonzero((offsets > TRAFFIC_MIN_DISTANCE_M) & (offsets < self.view_radius_m))
        placed = [a[0] for a in actors]
        added = []
        for point in rng.permutation(candidates)[: count * 6]:
            xy = graph.points[point]
            if any(np.linalg.norm(xy - p) < VEHICLE_SPACING_M for p in placed):
                continue
            extent = np.array([rng.uniform(*EGO_HALF_LENGTH_M), rng.uniform(*HALF_WIDTH_M)])
            added.append((xy.copy(), float(graph.point_yaw[point]), extent))
            placed.append(xy)
            if len(added) == count:
                break
        return added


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


def _side(ego: Pose, ego_extent, extent, gap: float, rng):
    """A crossing vehicle at the ego's side (T-bone or being T-boned) or alongside it (sideswipe)."""
    kind = rng.choice(["hit_side", "hits_side", "swipe"], p=[0.4, 0.35, 0.25])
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
    return (ego.xy + offset, float(yaw), extent)


def _head_on(ego: Pose, ego_extent, extent, gap: float, rng):
    """An oncoming vehicle nose to nose with the ego, slightly offset sideways."""
    yaw = ego.yaw + np.pi + np.deg2rad(rng.normal(0.0, 12.0))
    offset = _forward(ego.yaw) * (ego_extent[0] + extent[0] + gap)
    offset += _right(ego.yaw) * rng.uniform(-0.8, 0.8) * ego_extent[1]
    return (ego.xy + offset, float(yaw), extent)
