"""Oriented-box overlap (SAT) and the collision / off-road events the world reports for the ego."""

import math

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.core.state import CollisionKind
from vlmrl.core.world import EGO_ID, VehicleControl
from vlmrl.sim.collisions import boxes_overlap, overlapping_pairs
from vlmrl.sim.world import SimWorld


def overlap(a, b) -> bool:
    """a, b = (x, y, yaw_deg, half_length, half_width)."""
    xy_a, xy_b = np.array([a[:2]], float), np.array([b[:2]], float)
    yaw_a, yaw_b = np.radians([a[2]]), np.radians([b[2]])
    return bool(
        boxes_overlap(xy_a, yaw_a, np.array([a[3:]], float), xy_b, yaw_b, np.array([b[3:]], float))[0]
    )


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ((0, 0, 0, 2, 1), (3.9, 0, 0, 2, 1), True),  # rear-end, 0.1 m overlap
        ((0, 0, 0, 2, 1), (4.0, 0, 0, 2, 1), False),  # bumpers exactly touching
        ((0, 0, 0, 2, 1), (0, 2.0, 0, 2, 1), False),  # sides exactly touching
        ((0, 0, 0, 2, 1), (0, 1.99, 0, 2, 1), True),
        ((0, 0, 0, 2, 1), (0, 0, 90, 2, 1), True),  # crossing at the same centre
        ((0, 0, 0, 2, 1), (2.9, 0, 90, 2, 1), True),  # T-bone: b's side into a's front
        ((0, 0, 0, 2, 1), (3.0, 0, 90, 2, 1), False),  # b's side touching a's front bumper
        # A diamond off a's corner: the bounding boxes overlap (centre < 2.414) but the boxes do not (> 1.707).
        ((0, 0, 0, 1, 1), (1.8, 1.8, 45, 1, 1), False),
        ((0, 0, 0, 1, 1), (1.65, 1.65, 45, 1, 1), True),
        ((0, 0, 30, 2.4, 1.1), (0, 0, 210, 2.4, 1.1), True),  # identical footprint, opposite heading
    ],
)
def test_box_overlap_cases(a, b, expected):
    assert overlap(a, b) is expected
    assert overlap(b, a) is expected


def test_overlapping_pairs_finds_exactly_the_overlapping_pairs():
    xy = np.array([[0.0, 0.0], [3.9, 0.0], [20.0, 0.0], [20.0, 2.0], [50.0, 50.0]])
    yaw = np.zeros(5)
    extent = np.tile([2.0, 1.0], (5, 1))
    np.testing.assert_array_equal(overlapping_pairs(xy, yaw, extent), [[0, 1]])
    xy[3, 1] = 1.5
    np.testing.assert_array_equal(overlapping_pairs(xy, yaw, extent), [[0, 1], [2, 3]])


@pytest.fixture(scope="module")
def world():
    from vlmrl.maps import load_map

    return SimWorld(load_map(str(shared_map_path("Town02"))), seed=0)


def longest_lane(graph) -> int:
    lengths = np.where(graph.lane_junction < 0, graph.lane_length_m, 0.0)
    return int(np.argmax(lengths))


def test_ego_driving_into_a_stopped_vehicle_reports_a_vehicle_collision(world):
    world.reset(0)
    lane = longest_lane(world.graph)
    xy, yaw = world.graph.lane_point(lane, 40.0)
    world.spawn_ego(float(xy[0]), float(xy[1]), math.degrees(yaw))
    route = [lane, world.graph.successors[lane][0]]
    vehicle = world.add_vehicle(route, 60.0, speed_ms=0.0, desired_speed_ms=0.0)
    events = []
    for _ in range(120):
        snap = world.step(VehicleControl(throttle=0.6))
        if snap.collisions:
            events = snap.collisions
            break
    assert events, "the ego drove through a stopped vehicle without a collision"
    event = events[0]
    assert (event.actor_id, event.other_id, event.other_kind) == (EGO_ID, vehicle, int(CollisionKind.VEHICLE))
    assert event.speed_kmh == pytest.approx(snap.ego_speed_ms * 3.6) and event.speed_kmh > 5.0
    ego_front = snap.ego_xy + snap.ego_extent[0] * np.array(
        [math.cos(snap.ego_yaw_rad), math.sin(snap.ego_yaw_rad)]
    )
    other = snap.actor_xy[snap.actor_ids == vehicle][0]
    assert np.linalg.norm(ego_front - other) < snap.actor_extent[snap.actor_ids == vehicle][0, 0] + 1.5


def test_ego_off_the_road_is_reported_and_on_a_lane_is_not(world):
    world.reset(0)
    lane = longest_lane(world.graph)
    xy, yaw = world.graph.lane_point(lane, 50.0)
    right = np.array([-math.sin(yaw), math.cos(yaw)])
    half_width = 0.5 * float(world.graph.point_width[world.graph.lane_start[lane]])
    on_lane = world.spawn_ego(float(xy[0]), float(xy[1]), math.degrees(yaw))
    assert not on_lane.off_road
    edge = xy + right * (half_width + 0.5)  # beyond the lane, inside the 1 m margin
    assert not world.spawn_ego(float(edge[0]), float(edge[1]), math.degrees(yaw)).off_road
    far = xy + right * (half_width + 2.0)
    assert world.spawn_ego(float(far[0]), float(far[1]), math.degrees(yaw)).off_road
    x_min, y_min, _, _ = world.graph.bounds
    assert world.spawn_ego(x_min - 50.0, y_min - 50.0, 0.0).off_road


def test_off_road_raster_agrees_with_the_lane_graph_rule(world):
    """Off-road = farther than half the lane width + margin from every lane centre (graph.nearest)."""
    graph = world.graph
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = graph.bounds
    points = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], size=(3000, 2))
    nearest = graph.nearest(points)
    limit = 0.5 * graph.point_width[nearest.point] + world.drivable.margin_m
    clear = np.abs(nearest.distance_m - limit) > 0.5  # away from the boundary (the raster has 0.5 m cells)
    expected = nearest.distance_m > limit
    got = np.array([not world.drivable.on_road(float(x), float(y)) for x, y in points])
    assert clear.sum() > 2500
    np.testing.assert_array_equal(got[clear], expected[clear])
