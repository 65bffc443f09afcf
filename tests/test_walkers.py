"""Pedestrians: walkways from the maps (vlmrl.maps.sidewalks) and walkers in the simulator (vlmrl.sim.walkers)."""

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.maps import load_map

_graphs: dict = {}


def _graph(name: str):
    if name not in _graphs:
        _graphs[name] = load_map(shared_map_path(name) if name.startswith("Town") else name)
    return _graphs[name]


def _walkway(graph, e: int) -> np.ndarray:
    return graph.walk_points[graph.walk_start[e] : graph.walk_start[e + 1]]


def _distance_to_road(graph, xy: np.ndarray) -> np.ndarray:
    """Distance (K,) of points beyond the drivable area (negative inside): to the nearest lane centre
    minus half that lane's width."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(graph.points).query(xy)
    return dist - 0.5 * graph.point_width[idx]


def test_town02_sidewalks_are_its_opendrive_sidewalk_lanes_with_a_crossing_on_every_junction_arm():
    graph = _graph("Town02")
    sidewalks = np.flatnonzero(~graph.walk_crossing)
    crossings = np.flatnonzero(graph.walk_crossing)
    # Town02: 8 T-junctions, 3 arms each, sidewalks on both sides of every road.
    assert len(crossings) == 24
    points = np.concatenate([_walkway(graph, e) for e in sidewalks])
    # The sidewalk lanes' centres: 0.3 m shoulder + half of the 4 m sidewalk beyond the driving lanes.
    assert np.percentile(_distance_to_road(graph, points), 5) > 2.0
    # The sidewalks form closed loops around the blocks: no walkway ends at a dead end.
    degree = np.bincount(graph.walk_nodes.ravel())
    assert degree.min() >= 2
    for e in crossings:
        line = _walkway(graph, e)
        length = np.linalg.norm(line[-1] - line[0])
        assert 10.0 < length < 16.0  # two 4 m lanes, two shoulders, half of each sidewalk
        # Both ends on sidewalks, the middle on the road.
        for node in graph.walk_nodes[e]:
            assert any(not graph.walk_crossing[f] for f in np.flatnonzero((graph.walk_nodes == node).any(1)))
        assert _distance_to_road(graph, line).min() < -1.0


@pytest.mark.parametrize("name", ["grid_large", "grid_small"])
def test_generated_towns_get_walkways_along_their_road_edges(name):
    graph = _graph(name)
    sidewalks = np.flatnonzero(~graph.walk_crossing)
    assert len(sidewalks) > 0 and graph.walk_crossing.sum() >= 2 * graph.n_junctions
    points = np.concatenate([_walkway(graph, e) for e in sidewalks])
    beyond = _distance_to_road(graph, points)
    assert np.all(beyond > 1.0) and np.median(beyond) == pytest.approx(1.5, abs=0.2)
