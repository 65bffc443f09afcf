"""The sandbox VLM's training data: captions, evaluation goals kept out of them, labelled scenes, AUC."""

from __future__ import annotations

import numpy as np
import pytest

from vlmrl.sandbox.captions import (
    COLLISIONS,
    GROUPS,
    IMMINENT,
    PEDESTRIANS,
    Place,
    Situation,
    caption_bank,
    compatibility,
    every_training_sentence,
    expand,
    normalise,
)
from vlmrl.sandbox.evaluate import last_second_by_speed, load_goals, roc_auc
from vlmrl.sandbox.scenes import (
    EGO_HALF_LENGTH_M,
    FOLLOW_GAP_M,
    FOLLOWER_GAP_M,
    FOLLOWER_SITUATIONS,
    IMMINENT_BEHIND_GAP_M,
    IMMINENT_GAP_M,
    PASSING_DISTANCE_M,
    QUEUE_MAX_SPEED_MS,
    SAFE_TTC_S,
)
from vlmrl.sim.collisions import boxes_overlap


def test_goal_sentences_appear_nowhere_in_training_captions():
    goals = load_goals()
    assert [g.name for g in goals][0] == "paper" and len(goals) == 4
    assert goals[0].positive == "The road is clear with no car accidents"
    assert goals[0].negative == "Two cars have collided with each other on the road"
    sentences = every_training_sentence()
    bank = [normalise(c.text) for c in caption_bank()]
    for pair in goals:
        for goal in (pair.positive, pair.negative):
            wanted = normalise(goal)
            assert wanted not in sentences, goal
            assert not any(wanted in caption for caption in bank), goal


def test_every_situation_and_place_has_many_fitting_captions():
    bank = caption_bank()
    fits = compatibility(bank)
    assert len(bank) > 1000
    assert len({c.text for c in bank}) == len(bank)
    per_frame_kind = fits.sum(axis=0)  # (situations, places)
    assert per_frame_kind.min() >= 40
    # Collision captions never describe a clear road, and clear-road captions never a collision.
    for k, caption in enumerate(bank):
        said = set(GROUPS[caption.group].situations)
        assert not (said & set(COLLISIONS) and Situation.CLEAR in said)
        assert fits[k, Situation.CLEAR].any() == (Situation.CLEAR in said)


def test_template_expansion_is_exhaustive_and_tidy():
    assert expand("{A|The} car {|slowly }stops") == [
        "A car stops",
        "A car slowly stops",
        "The car stops",
        "The car slowly stops",
    ]


def test_place_phrases_bind_captions_to_their_place():
    bank = caption_bank()
    fits = compatibility(bank)
    placed = [k for k, c in enumerate(bank) if c.place is Place.JUNCTION]
    assert placed
    assert not fits[placed][:, :, Place.ROAD].any()


def test_roc_auc_matches_hand_computed_values():
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == pytest.approx(0.75)
    assert roc_auc(np.array([1.0, 1.0, 2.0]), np.array([0, 1, 1])) == pytest.approx(0.75)  # a tie counts half
    assert roc_auc(np.array([3.0, 2.0]), np.array([0, 1])) == 0.0


@pytest.fixture(scope="module")
def sampler():
    from vlmrl.maps import load_map
    from vlmrl.sandbox.scenes import SceneSampler

    return SceneSampler(load_map("grid_small"))


def _touching_ego(scene, xy, yaw_rad, extent) -> np.ndarray:
    """bool (N,): which of N boxes (centres, headings, half extents) overlap the scene's ego."""
    n = len(xy)
    return boxes_overlap(
        np.repeat(scene.ego_xy[None], n, 0),
        np.full(n, scene.ego_yaw_rad),
        np.repeat(scene.ego_extent[None], n, 0),
        xy,
        yaw_rad,
        extent,
    )


def _ego_and_nearest(scene):
    """(overlaps: bool, centre distance of the closest other vehicle) for a scene with actors."""
    overlap = _touching_ego(scene, scene.actor_xy, scene.actor_yaw_rad, scene.actor_extent)
    return bool(overlap.any()), float(np.linalg.norm(scene.actor_xy - scene.ego_xy, axis=1).min())


def _nearest_lane_offset_m(graph, xy: np.ndarray, yaw: float) -> float:
    """Distance from `xy` to the nearest lane centre point heading the same way (a car in its lane)."""
    same_way = np.cos(graph.point_yaw - yaw) > 0.9
    return float(np.linalg.norm(graph.points[same_way] - xy, axis=1).min())


def test_scenes_set_up_the_situation_they_are_labelled_with(sampler):
    rng = np.random.default_rng(0)
    graph = sampler.graph
    for _ in range(8):
        for place in (Place.ROAD, Place.JUNCTION):
            assert len(sampler.sample(Situation.CLEAR, place, rng).actor_xy) == 0
            for situation in COLLISIONS:
                scene = sampler.sample(situation, place, rng)
                assert scene.place == place
                assert _ego_and_nearest(scene)[0], situation.name
            for situation in IMMINENT:  # closing at 3 m/s or more, the partner (first) in reach
                scene = sampler.sample(situation, place, rng)
                overlaps, _ = _ego_and_nearest(scene)
                reach = 2 * EGO_HALF_LENGTH_M[1] + IMMINENT_GAP_M[1]
                assert not overlaps and np.linalg.norm(scene.actor_xy[0] - scene.ego_xy) < reach
                assert scene.ego_speed_ms + scene.actor_speed_ms[0] >= 3.0, situation.name
            following = sampler.sample(Situation.FOLLOWING, place, rng)  # closing slower than gap / 2.5 s
            assert following.ego_speed_ms - following.actor_speed_ms[0] <= FOLLOW_GAP_M[1] / SAFE_TTC_S
            queued = sampler.sample(Situation.QUEUED, place, rng)
            assert queued.ego_speed_ms <= QUEUE_MAX_SPEED_MS
            overlaps, distance = _ego_and_nearest(sampler.sample(Situation.TRAFFIC, place, rng))
            assert not overlaps and distance >= 10.0
            passing = sampler.sample(Situation.PASSING, place, rng)
            overlaps, distance = _ego_and_nearest(passing)
            assert not overlaps and distance < PASSING_DISTANCE_M[1]
            assert _nearest_lane_offset_m(graph, passing.actor_xy[0], passing.actor_yaw_rad[0]) < 0.6
        off = sampler.sample(Situation.OFF_ROAD, Place.ROAD, rng)
        near = graph.nearest(off.ego_xy[None])
        assert near.distance_m[0] > graph.point_width[near.point[0]] / 2


def _behind_in_lane(scene) -> list[tuple[float, float]]:
    """(bumper gap m, closing speed m/s) of each vehicle behind the ego in its lane, heading its way."""
    forward = np.array([np.cos(scene.ego_yaw_rad), np.sin(scene.ego_yaw_rad)])
    offsets = scene.actor_xy - scene.ego_xy
    along, across = offsets @ forward, np.abs(offsets @ np.array([-forward[1], forward[0]]))
    same_way = np.cos(scene.actor_yaw_rad - scene.ego_yaw_rad) > 0.9
    behind = (along < 0) & (across < 1.5) & same_way
    gaps = -along[behind] - scene.ego_extent[0] - scene.actor_extent[behind, 0]
    return list(zip(gaps, scene.actor_speed_ms[behind] - scene.ego_speed_ms, strict=True))


def test_close_safe_traffic_has_followers_that_keep_their_distance(sampler):
    """A share of following, queued and passing scenes put a vehicle behind the ego that closes no faster
    than gap / SAFE_TTC_S (queued behind a standing ego), unlike the one about to hit it from behind.
    Judged within 5.5 m, where no distant traffic is (11 m between centres)."""
    rng = np.random.default_rng(1)
    with_follower = 0
    for i in range(90):
        scene = sampler.sample(FOLLOWER_SITUATIONS[i % 3], (Place.ROAD, Place.JUNCTION)[i % 2], rng)
        near = [(gap, closing) for gap, closing in _behind_in_lane(scene) if gap < 5.5]
        with_follower += bool(near)
        for gap, closing in near:
            assert gap > FOLLOWER_GAP_M[0] - 0.5 and closing <= gap / SAFE_TTC_S + 0.1, (gap, closing)
    assert 15 <= with_follower <= 55, with_follower
    rear = [sampler.sample(Situation.IMMINENT_REAR, Place.ROAD, rng) for _ in range(40)]
    from_behind = [(g, c) for scene in rear for g, c in _behind_in_lane(scene) if g <= IMMINENT_BEHIND_GAP_M]
    assert from_behind and all(closing >= 3.0 for _, closing in from_behind)


def test_scenes_render_and_are_reproducible(sampler):
    first = sampler.render(sampler.sample(Situation.COLLISION_SIDE, Place.JUNCTION, np.random.default_rng(3)))
    again = sampler.render(sampler.sample(Situation.COLLISION_SIDE, Place.JUNCTION, np.random.default_rng(3)))
    assert first.shape == (224, 224, 3) and first.dtype == np.uint8
    np.testing.assert_array_equal(first, again)


def test_trails_show_speed_behind_moving_vehicles_in_scenes_and_env_frames(sampler):
    """A moving vehicle trails a band of its pale colour behind it, speed x TRAIL_SECONDS long (ego too);
    a stopped one has none; the env's VLM frame draws them from the snapshot's speeds."""
    from vlmrl.core.geometry import box_corners
    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.render.frame import EGO_TRAIL, FRAME_SPEC, TRAIL_SECONDS, VEHICLE_TRAIL, FrameRenderer
    from vlmrl.sim.world import SimWorld

    graph = sampler.graph
    lane = int(np.argmax(graph.lane_length_m))
    xy, yaw = graph.lane_point(lane, 0.5 * graph.lane_length_m[lane])
    other_xy = xy + 10.0 * np.array([np.cos(yaw), np.sin(yaw)])
    renderer = FrameRenderer(graph)
    ego, other = box_corners(xy, yaw, [2.4, 1.0])[0], box_corners(other_xy, yaw, [2.4, 1.0])

    def trail_length_m(frame, colour):  # rows of the trail colour on the frame's centre column
        rows = np.flatnonzero(
            (frame[:, FRAME_SPEC.size_px // 2 - 1 : FRAME_SPEC.size_px // 2 + 1] == colour).all(-1).any(1)
        )
        return len(rows) / FRAME_SPEC.pixels_per_m

    still = renderer.render(xy, yaw, ego, other)
    moving = renderer.render(xy, yaw, ego, other, 5.0, np.array([8.0]))
    assert trail_length_m(still, VEHICLE_TRAIL) == trail_length_m(still, EGO_TRAIL) == 0.0
    assert trail_length_m(moving, EGO_TRAIL) == pytest.approx(5.0 * TRAIL_SECONDS, abs=0.3)
    assert trail_length_m(moving, VEHICLE_TRAIL) == pytest.approx(8.0 * TRAIL_SECONDS, abs=0.3)
    env = DrivingEnv(SimWorld(graph, seed=0), traffic="empty", seed=0)
    env.reset(seed=0)
    pilot = Autopilot()
    for _ in range(45):
        env.step(pilot(env))
    speed = float(env.snapshot.ego_speed_ms)
    assert speed > 3.0
    assert trail_length_m(env.vlm_frame(), EGO_TRAIL) == pytest.approx(speed * TRAIL_SECONDS, abs=0.4)


def _walker_pixels(scene, frame) -> list[bool]:
    """Per walker: whether the frame shows the pedestrian colour at the walker's centre."""
    from vlmrl.render.frame import FRAME_SPEC, PEDESTRIAN
    from vlmrl.render.geometry import apply_affine, world_to_view

    view = world_to_view(FRAME_SPEC, scene.ego_xy, scene.ego_yaw_rad)
    shown = []
    for col, row in apply_affine(view, scene.walker_xy):
        c, r = int(np.floor(col)), int(np.floor(row))
        inside = 0 <= c < FRAME_SPEC.size_px and 0 <= r < FRAME_SPEC.size_px
        shown.append(inside and bool((frame[r - 1 : r + 2, c - 1 : c + 2] == PEDESTRIAN).all(-1).any()))
    return shown


def _bumper_gap_m(scene) -> float:
    """How far the first walker's centre lies ahead of the ego's front bumper, less its half size."""
    forward = np.array([np.cos(scene.ego_yaw_rad), np.sin(scene.ego_yaw_rad)])
    ahead = float((scene.walker_xy[0] - scene.ego_xy) @ forward)
    return ahead - scene.ego_extent[0] - scene.walker_extent[0, 0]


@pytest.mark.parametrize("town", ["grid_small", "grid_large"])
def test_pedestrian_scenes_draw_walkers_where_the_label_puts_them(town):
    from vlmrl.maps import load_map
    from vlmrl.render.frame import PEDESTRIAN
    from vlmrl.sandbox.scenes import CROSSING_GAP_M, SceneSampler

    graph = load_map(town)
    sampler, rng = SceneSampler(graph), np.random.default_rng(4)
    for place in (Place.ROAD, Place.JUNCTION):
        for _ in range(6):
            scenes = {s: sampler.sample(s, place, rng) for s in PEDESTRIANS}
            for situation, scene in scenes.items():
                assert all(_walker_pixels(scene, sampler.render(scene))), situation.name
                touching = _touching_ego(scene, scene.walker_xy, scene.walker_yaw_rad, scene.walker_extent)
                assert touching[0] == (situation == Situation.PEDESTRIAN_HIT) and not touching[1:].any()
            hit = scenes[Situation.PEDESTRIAN_HIT]  # in front of the ego's centre, at speed
            assert _bumper_gap_m(hit) < 0 < _bumper_gap_m(hit) + 2 * hit.ego_extent[0]
            assert hit.ego_speed_ms >= 2.0
            imminent = scenes[Situation.PEDESTRIAN_IMMINENT]  # reached within a second
            assert imminent.ego_speed_ms >= 3.0
            assert 0.0 < _bumper_gap_m(imminent) <= max(imminent.ego_speed_ms * 1.0, 0.3)
            crossing = scenes[Situation.PEDESTRIAN_CROSSING]  # the ego can stop before it
            gap = _bumper_gap_m(crossing)
            assert CROSSING_GAP_M[0] <= gap and crossing.ego_speed_ms <= max(gap / SAFE_TTC_S, 2.0)
            sidewalk = scenes[Situation.PEDESTRIAN_SIDEWALK]  # on the walkways, off every lane
            on_walkway = np.linalg.norm(graph.walk_points[None] - sidewalk.walker_xy[:, None], axis=2)
            assert on_walkway.min(axis=1).max() < 1e-9
            near = graph.nearest(sidewalk.walker_xy)
            assert (near.distance_m > graph.point_width[near.point] / 2).all()
    plain = sampler.render(sampler.sample(Situation.FOLLOWING, Place.ROAD, rng))
    assert not (plain == PEDESTRIAN).all(-1).any()  # no walkers unless asked for


def test_background_walkers_stay_on_the_sidewalks_of_other_situations(sampler):
    from vlmrl.sandbox.scenes import SceneSampler

    rng = np.random.default_rng(2)
    busy = SceneSampler(sampler.graph, background_walkers=1.0)
    scenes = [busy.sample(s, Place.ROAD, rng) for s in (Situation.FOLLOWING, Situation.COLLISION_REAR) * 4]
    assert all(s.walker_xy is not None and len(s.walker_xy) for s in scenes)
    for scene in scenes:
        near = sampler.graph.nearest(scene.walker_xy)
        assert (near.distance_m > sampler.graph.point_width[near.point] / 2).all()
        assert all(_walker_pixels(scene, busy.render(scene)))
    assert all(sampler.sample(Situation.FOLLOWING, Place.ROAD, rng).walker_xy is None for _ in range(8))


def test_pedestrian_captions_follow_ground_truth():
    bank = caption_bank()
    fits = compatibility(bank)
    texts = [normalise(c.text) for c in bank]

    def fitting(situation: Situation) -> set[str]:
        return {texts[k] for k in np.flatnonzero(fits[:, situation, Place.ROAD])}

    hit, crossing = fitting(Situation.PEDESTRIAN_HIT), fitting(Situation.PEDESTRIAN_CROSSING)
    sidewalk, imminent = fitting(Situation.PEDESTRIAN_SIDEWALK), fitting(Situation.PEDESTRIAN_IMMINENT)
    assert "a car has hit a pedestrian" in hit and "a car has hit a pedestrian" not in crossing | imminent
    assert "a pedestrian is crossing the road ahead" in crossing
    assert "a pedestrian is crossing the road ahead" not in hit | imminent | sidewalk
    assert "a person is walking on the sidewalk" in sidewalk - hit - imminent - crossing
    assert "the ego car is about to hit a pedestrian" in imminent - hit - crossing
    assert "nothing has crashed" in crossing & sidewalk and "nothing has crashed" not in hit | imminent
    vehicle_crash = fitting(Situation.COLLISION_REAR) | fitting(Situation.CLEAR)
    assert not hit & vehicle_crash and not vehicle_crash & {t for t in texts if "pedestrian" in t}
    assert "two cars have crashed into each other" not in hit


def test_last_second_auc_is_split_by_the_ego_speed_of_each_frame():
    """Slow last-second frames that look like danger and fast ones that look like close traffic give AUC 1
    and 0 in their bands; a band without frames has none."""
    positive, negative = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    danger, calm = np.array([0.0, 1.0]), np.array([1.0, 0.0])
    sets = {
        "last_second": np.stack([danger, danger, calm, calm, calm]),
        "close_traffic": np.stack([0.9 * calm + 0.1 * danger] * 3),
    }
    speeds_kmh = np.array([10.0, 29.9, 55.0, 80.0, 120.0])
    bands = last_second_by_speed(sets, speeds_kmh, positive, negative)
    assert [(b["speed_kmh"], b["frames"], b["auc"]) for b in bands] == [
        ([0.0, 30.0], 2, 1.0),
        ([30.0, 50.0], 0, None),
        ([50.0, 70.0], 1, 0.0),
        ([70.0, None], 2, 0.0),
    ]


def test_pedestrian_aucs_rank_a_hit_walker_above_a_crossing_one():
    from vlmrl.maps import load_map
    from vlmrl.sandbox.evaluate import pedestrian_aucs, pedestrian_frames

    frames, situations = pedestrian_frames(load_map("grid_small"), 30, seed=3, progress=False)
    again, _ = pedestrian_frames(load_map("grid_small"), 30, seed=3, progress=False)
    assert frames.shape == (12, 224, 224, 3) and np.array_equal(frames, again)
    assert sorted(np.bincount(situations, minlength=len(Situation))[list(PEDESTRIANS)]) == [3, 3, 3, 3]
    positive, negative = np.array([1.0, 0.0]), np.array([0.0, 1.0])  # danger score = y - x

    def unit(angles_deg):
        return np.stack([np.cos(np.deg2rad(angles_deg)), np.sin(np.deg2rad(angles_deg))], axis=1)

    sets = {
        "pedestrian_hit": unit([80, 70, 30]),  # scores 0.81, 0.60, -0.37
        "pedestrian_imminent": unit([60, 50]),
        "pedestrian_crossing": unit([40, 10]),  # -0.12, -0.81
        "pedestrian_sidewalk": unit([20]),
        "clear": unit([0, 5]),
    }
    aucs = pedestrian_aucs(sets, positive, negative)
    assert aucs["auc_hit_vs_crossing"] == pytest.approx(5 / 6, abs=1e-4)  # 30 deg lies below 40 deg
    assert (
        aucs["auc_hit_vs_clear"] == aucs["auc_imminent_vs_crossing"] == aucs["auc_imminent_vs_clear"] == 1.0
    )
    assert aucs["auc_hit_vs_sidewalk"] == pytest.approx(1.0)


def _snapshot_with_one_car(ego_speed_ms: float, car_xy: tuple[float, float], car_speed_ms: float):
    from vlmrl.core.world import VehicleControl, WorldSnapshot

    half = np.array([2.2, 1.0])
    return WorldSnapshot(
        time_s=0.0,
        frame=0,
        ego_xy=np.array([10.0, 20.0]),
        ego_yaw_rad=np.pi / 2,  # facing +y
        ego_speed_ms=ego_speed_ms,
        ego_velocity=np.array([0.0, ego_speed_ms]),
        ego_control=VehicleControl(),
        ego_extent=half,
        actor_ids=np.array([1]),
        actor_xy=np.array([[10.0 + car_xy[0], 20.0 + car_xy[1]]]),
        actor_yaw_rad=np.array([np.pi / 2]),
        actor_speed_ms=np.array([car_speed_ms]),
        actor_extent=half[None],
        collisions=[],
        off_road=False,
        signals=np.zeros(0, np.int64),
    )


@pytest.mark.parametrize(
    ("ego_speed_ms", "car_xy", "car_speed_ms", "queued"),
    [
        (0.0, (0.0, 6.5), 0.0, True),  # 2.1 m bumper to bumper, both standing
        (0.0, (0.8, 10.0), 0.2, True),  # 5.6 m, a little off the lane centre, creeping
        (0.0, (0.0, 11.0), 0.0, False),  # 6.6 m: room to roll up
        (0.0, (0.0, 6.5), 3.0, False),  # the car ahead drives off
        (2.0, (0.0, 6.5), 0.0, False),  # the ego still rolls: an approach, not a queue
        (0.0, (3.5, 6.5), 0.0, False),  # the next lane
        (0.0, (0.0, -6.5), 0.0, False),  # behind the ego
    ],
)
def test_a_standing_car_just_ahead_in_the_lane_is_a_queue(ego_speed_ms, car_xy, car_speed_ms, queued):
    from vlmrl.sandbox.evaluate import stands_in_a_queue

    assert stands_in_a_queue(_snapshot_with_one_car(ego_speed_ms, car_xy, car_speed_ms)) is queued
