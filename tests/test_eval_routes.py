"""Validation routes: 10 per map, deterministic, by the test routes' rule, sharing no start point (and so
no pair) with the test routes; a map too small for both is one UserError naming it."""

from __future__ import annotations

import pytest
from conftest import straight_road_xodr

from vlmrl.core.errors import UserError
from vlmrl.envs.eval_routes import (
    MAX_LENGTH_M,
    N_EVAL_ROUTES,
    eval_routes,
    junctions_crossed,
    routes_for,
    validation_routes,
)
from vlmrl.maps import load_map, plan_route


def test_validation_routes_are_disjoint_from_the_test_routes(lane_graph):
    test, validation = eval_routes(lane_graph), validation_routes(lane_graph)
    assert len(test) == len(validation) == N_EVAL_ROUTES
    assert not set(test) & set(validation)
    assert not {start for start, _ in test} & {start for start, _ in validation}
    assert len({start for start, _ in validation}) == N_EVAL_ROUTES
    assert routes_for(lane_graph, "test") == test and routes_for(lane_graph, "validation") == validation
    junctions = [junctions_crossed(lane_graph, plan_route(lane_graph, s, g).lanes) for s, g in test]
    for start, goal in validation:  # the same rule: as long and as many junctions as the test routes ask
        plan = plan_route(lane_graph, start, goal)
        assert plan.length_m <= MAX_LENGTH_M
        assert junctions_crossed(lane_graph, plan.lanes) >= min(junctions)


def test_validation_routes_are_deterministic():
    from vlmrl.envs import eval_routes as module

    graph = load_map("grid_small")
    first = validation_routes(graph)
    module._CACHE.clear()  # derived again from scratch, not read back
    assert validation_routes(graph) == first and eval_routes(graph)[0] == (94, 8)


def test_a_map_without_spawn_points_for_validation_routes_is_named(tmp_path):
    path = tmp_path / "short_road.xodr"
    path.write_text(straight_road_xodr(length_m=150.0))
    graph = load_map(str(path))
    assert len(eval_routes(graph)) == N_EVAL_ROUTES  # 14 spawn points: enough for the test routes only
    with pytest.raises(UserError, match=r"map 'short_road'.* validation routes"):
        validation_routes(graph)
    with pytest.raises(UserError, match="unknown route split 'train'"):
        routes_for(graph, "train")
