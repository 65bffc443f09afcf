"""The server's map (a real carla.Map, built offline from CARLA's own Town01/Town02 OpenDRIVE) compiled
into our LaneGraph: identical to the simulator's graph of the same file, and consistent with CARLA's own
waypoint queries; spawn heights and the off-road rule."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.carla.maps import SPAWN_LIFT_M, graph_of, level_name, on_road, spawn_heights

carla = pytest.importorskip("carla", reason="the carla client library is not installed")

_maps: dict = {}


def carla_map(town: str):
    """carla.Map(name, xodr) of a CARLA town from ../shared, built once per session."""
    if town not in _maps:
        _maps[town] = carla.Map(town, shared_map_path(town).read_text())
    return _maps[town]


@pytest.mark.parametrize("town", ["Town01", "Town02"])
def test_graph_of_the_server_map_equals_the_simulators_graph_of_the_same_file(town, tmp_path):
    from vlmrl.maps import load_map

    ours = load_map(shared_map_path(town), use_cache=False)
    served = graph_of(carla_map(town), use_cache=False)
    assert served.name == town
    arrays, expected = served.arrays(), ours.arrays()
    assert arrays.keys() == expected.keys()
    for key, value in expected.items():
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)


def test_graph_of_is_cached_by_the_opendrive_hash(tmp_path):
    cmap = carla_map("Town02")
    first = graph_of(cmap, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = graph_of(cmap, "Town02", cache_dir=tmp_path)
    np.testing.assert_array_equal(again.points, first.points)
    np.testing.assert_array_equal(again.successor_index, first.successor_index)


@pytest.mark.parametrize("town", ["Town01", "Town02"])
def test_lane_points_agree_with_carlas_waypoint_queries(town):
    """Every centre point outside junctions: CARLA's nearest driving waypoint is on the same OpenDRIVE road
    and lane, heading the same way, and at the same place (CARLA snaps to its own sampling: cm on straights,
    under 0.3 m in the tightest curves)."""
    cmap = carla_map(town)
    graph = graph_of(cmap, use_cache=False)
    outside = np.flatnonzero(graph.lane_junction[graph.point_lane] < 0)
    assert len(outside) > 2000
    gaps = []
    for point in outside:
        lane = graph.point_lane[point]
        x, y = graph.points[point]
        wp = cmap.get_waypoint(
            carla.Location(x=float(x), y=float(y), z=0.0), lane_type=carla.LaneType.Driving
        )
        assert (wp.road_id, wp.lane_id) == (graph.lane_road_id[lane], graph.lane_lane_id[lane])
        assert np.cos(np.radians(wp.transform.rotation.yaw) - graph.point_yaw[point]) > 0.99
        gaps.append(np.hypot(wp.transform.location.x - x, wp.transform.location.y - y))
    assert np.median(gaps) < 0.01 and np.percentile(gaps, 99) < 0.2 and max(gaps) < 0.3


def test_spawn_heights_are_the_road_surface_plus_the_lift():
    cmap = carla_map("Town01")
    graph = graph_of(cmap, use_cache=False)
    heights = spawn_heights(cmap, graph)
    assert heights.shape == (len(graph.spawn_points),) and len(heights) > 100
    for i in range(0, len(heights), 17):
        x, y, _ = graph.spawn_points[i]
        wp = cmap.get_waypoint(carla.Location(x=float(x), y=float(y), z=0.0))
        assert heights[i] == pytest.approx(wp.transform.location.z + SPAWN_LIFT_M)


def test_off_road_rule_agrees_with_the_simulators_drivable_mask():
    from vlmrl.sim.lanes import DrivableMask, LaneTable

    graph = graph_of(carla_map("Town02"), use_cache=False)
    margin = 1.0
    mask = DrivableMask(graph, LaneTable(graph), margin)
    rng = np.random.default_rng(0)
    lo, hi = graph.points.min(axis=0) - 20, graph.points.max(axis=0) + 20
    xy = rng.uniform(lo, hi, size=(4000, 2))
    nearest = graph.nearest(xy)
    slack = nearest.distance_m - (0.5 * graph.point_width[nearest.point] + margin)
    clear = np.abs(slack) > 0.75  # away from the boundary, where the simulator's 0.5 m raster decides
    ours = on_road(graph, xy, margin)
    sims = np.array([mask.on_road(x, y) for x, y in xy])
    assert clear.sum() > 3000 and ours[clear].any() and (~ours[clear]).any()
    np.testing.assert_array_equal(ours[clear], sims[clear])
    centres = graph.points[::11]
    assert on_road(graph, centres, 0.0).all()


def test_level_name():
    assert level_name("Carla/Maps/Town02") == "Town02"
    assert level_name("/Game/Carla/Maps/Town10HD_Opt/") == "Town10HD_Opt"
    assert level_name("Town01") == "Town01"
