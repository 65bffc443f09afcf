"""env.pedestrians on the ego's side: the BEV's pedestrian channel, walkers in the VLM frame, a collision
with a walker reported as its own kind (and its driving-score penalty), the autopilot yielding to walkers,
and determinism with walkers, all on the real simulator and Town02's sidewalks."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.core.geometry import box_corners
from vlmrl.core.state import CollisionKind, Termination
from vlmrl.envs.autopilot import Autopilot
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.envs.eval_routes import eval_routes
from vlmrl.maps import load_map, plan_route
from vlmrl.metrics import INFRACTION_PENALTIES, RouteEpisodeAccumulator, episode_driving_score
from vlmrl.render.bev import BEV_CHANNELS, BEV_SPEC, PEDESTRIAN_CHANNEL, BevRenderer, Walkers
from vlmrl.render.frame import FRAME_SPEC, PEDESTRIAN, FrameRenderer
from vlmrl.render.geometry import apply_affine, world_to_view
from vlmrl.sim.world import SimWorld
from vlmrl.worlds import make_env

WALKER_ID_BASE = 1_000_000  # the agreed first walker id


@pytest.fixture(scope="module")
def town02():
    return load_map(shared_map_path("Town02"))


def crossing_on_route(graph) -> tuple[int, int, int, float]:
    """(start, goal, crossing walkway, s along it) of a test route whose path a road crossing meets
    25..60 m after its start."""
    for start, goal in eval_routes(graph):
        route = plan_route(graph, start, goal).waypoints
        route_s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
        for walkway in np.flatnonzero(graph.walk_crossing).tolist():
            points = graph.walk_points[graph.walk_start[walkway] : graph.walk_start[walkway + 1]]
            gaps = np.linalg.norm(points[:, None] - route[None], axis=2)
            k, i = np.unravel_index(np.argmin(gaps), gaps.shape)
            if gaps[k, i] < 0.7 and 25.0 < route_s[i] < 60.0:
                along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
                return start, goal, walkway, float(along[k])
    raise AssertionError("no test route of Town02 meets a road crossing")


def walker_in_the_path(graph) -> tuple[DrivingEnv, SimWorld, int]:
    """An eval env (one random walker, so a pedestrian channel) whose route runs into a second walker
    standing on a road crossing; (env, world, the second walker's id)."""
    start, goal, walkway, s = crossing_on_route(graph)
    world = SimWorld(graph, seed=0)
    env = DrivingEnv(world, traffic="empty", pedestrians=1, eval_mode=True)
    env.reset(seed=0, options={"route": (start, goal)})
    return env, world, world.add_walker(walkway, s, speed_ms=0.0)


def test_pedestrian_channel_marks_a_walker_at_its_position(town02):
    ego, yaw = town02.points[0], float(town02.point_yaw[0])
    walker_xy = ego + 6.0 * np.array([np.cos(yaw), np.sin(yaw)]) + 2.0 * np.array([-np.sin(yaw), np.cos(yaw)])
    walkers = Walkers(walker_xy[None], np.array([yaw]), np.array([[0.3, 0.3]]))
    renderer = BevRenderer(town02, pedestrians=True)
    assert renderer.channels == (*BEV_CHANNELS, PEDESTRIAN_CHANNEL)
    ego_box = box_corners(ego, yaw, np.array([2.4, 1.1]))[0]
    empty = [np.zeros((0, 4, 2))] * 4
    masks = renderer.render(ego, yaw, ego_box, np.zeros((0, 2)), empty, walkers=walkers)
    col, row = apply_affine(world_to_view(BEV_SPEC, ego, yaw), walker_xy)
    assert (col, row) == pytest.approx((BEV_SPEC.ego_pixel[0] + 3.2, BEV_SPEC.ego_pixel[1] - 9.6))
    rows, cols = np.nonzero(masks[renderer.channels.index(PEDESTRIAN_CHANNEL)] == 255)
    assert len(rows) >= 4  # at least 2 x 2 px, though a 0.6 m walker is under a pixel at 1.6 px/m
    assert abs(rows.mean() - row) <= 0.5 and abs(cols.mean() - col) <= 0.5
    assert np.array_equal(
        masks[: len(BEV_CHANNELS)], BevRenderer(town02).render(ego, yaw, ego_box, np.zeros((0, 2)), empty)
    )
    none = renderer.render(ego, yaw, ego_box, np.zeros((0, 2)), empty)
    assert not none[renderer.channels.index(PEDESTRIAN_CHANNEL)].any()


def test_vlm_frame_draws_walkers_and_is_unchanged_without(town02):
    ego, yaw = town02.points[0], float(town02.point_yaw[0])
    ego_box = box_corners(ego, yaw, np.array([2.4, 1.1]))[0]
    frames = FrameRenderer(town02)
    plain = frames.render(ego, yaw, ego_box, np.zeros((0, 4, 2)))
    assert not (plain == PEDESTRIAN).all(axis=2).any()
    ahead = ego + 8.0 * np.array([np.cos(yaw), np.sin(yaw)])
    walkers = Walkers(ahead[None], np.array([yaw]), np.array([[0.3, 0.3]]))
    drawn = frames.render(ego, yaw, ego_box, np.zeros((0, 4, 2)), walkers=walkers)
    rows, cols = np.nonzero((drawn == PEDESTRIAN).all(axis=2))
    col, row = apply_affine(world_to_view(FRAME_SPEC, ego, yaw), ahead)
    assert len(rows) >= 16 and abs(rows.mean() - row) < 1.0 and abs(cols.mean() - col) < 1.0
    changed = (drawn != plain).any(axis=2)
    assert changed.sum() == len(rows)  # the walker's box and nothing else
    empty = Walkers(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    assert np.array_equal(frames.render(ego, yaw, ego_box, np.zeros((0, 4, 2)), walkers=empty), plain)


def test_hitting_a_walker_is_a_pedestrian_collision_with_its_penalty(town02):
    env, world, walker_id = walker_in_the_path(town02)
    assert walker_id >= WALKER_ID_BASE
    pilot = Autopilot()
    record = RouteEpisodeAccumulator()
    for _ in range(300):  # the autopilot's steering, a blind pedal
        _, _, terminated, _, info = env.step(np.array([pilot(env)[0], 0.6], dtype=np.float32))
        record.step(info["state"])
        if terminated:
            break
    state = info["state"]
    assert terminated and info["termination"] == "collision"
    assert (
        int(state.collision_kind) == CollisionKind.PEDESTRIAN
        and int(state.termination) == Termination.COLLISION
    )
    assert [(e.other_id, e.other_kind) for e in env.snapshot.collisions] == [
        (walker_id, CollisionKind.PEDESTRIAN)
    ]
    episode = record.finish(
        "collision",
        map="Town02",
        traffic="empty",
        seed=0,
        route_index=0,
        repeat=0,
        start=0,
        goal=1,
        episode_seed=0,
        route_length_m=200.0,
    )
    assert episode.collision_kind == "pedestrian" and episode.infractions[0] == "collisions_pedestrian"
    assert INFRACTION_PENALTIES["collisions_pedestrian"] == 0.50
    assert episode_driving_score(episode) == pytest.approx(
        episode.route_completion * 0.50 * (1.0 - min(episode.off_route_m / 200.0, 1.0))
    )


def test_autopilot_stops_for_a_walker_in_its_path(town02):
    env, world, walker_id = walker_in_the_path(town02)
    pilot = Autopilot()
    for _ in range(300):
        obs, _, terminated, _, info = env.step(pilot(env))
        assert not terminated, info.get("termination")
    snap = env.snapshot
    walker_xy = snap.walker_xy[list(snap.walker_ids).index(walker_id)]
    gap = float(np.linalg.norm(walker_xy - snap.ego_xy)) - float(snap.ego_extent[0])
    assert snap.ego_speed_ms < 0.1 and 0.5 < gap < 10.0  # waiting before the walker
    col, row = apply_affine(world_to_view(BEV_SPEC, snap.ego_xy, snap.ego_yaw_rad), walker_xy)
    pedestrians = obs["bev"][list(BEV_CHANNELS).index("ego") + 1]
    assert pedestrians[int(round(row)), int(round(col))] == 255  # and the observation shows it there


def test_env_pedestrians_puts_walkers_in_the_world_and_the_bev(town02):
    env = make_env(str(shared_map_path("Town02")), "regular", pedestrians=30, seed=3)
    obs, _ = env.reset(seed=3)
    snap = env.snapshot
    assert len(snap.walker_ids) == 30 and (snap.walker_ids >= WALKER_ID_BASE).all()
    assert obs["bev"].shape == (len(BEV_CHANNELS) + 1, BEV_SPEC.size_px, BEV_SPEC.size_px)
    assert env.observation_space.contains(obs)
    assert len(DrivingEnv(SimWorld(town02, seed=0)).reset(seed=3)[0]["bev"]) == len(BEV_CHANNELS)


def test_autopilot_among_walkers_hits_none_and_runs_are_deterministic(town02):
    def drive(seed: int) -> tuple[list, list]:
        env = make_env(str(shared_map_path("Town02")), "regular", pedestrians=30, eval_mode=True, seed=seed)
        pilot, kinds, trace = Autopilot(), [], []
        obs, _ = env.reset(seed=seed, options={"route_index": 1})
        for _ in range(600):
            obs, _, terminated, truncated, info = env.step(pilot(env))
            kinds.append(int(info["state"].collision_kind))
            trace.append((env.snapshot.walker_xy.copy(), obs["bev"].copy()))
            if terminated or truncated:
                break
        return kinds, trace

    kinds, trace = drive(5)
    assert CollisionKind.PEDESTRIAN not in kinds
    again_kinds, again = drive(5)
    assert again_kinds == kinds and len(again) == len(trace)
    assert all(
        np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(trace, again, strict=True)
    )
