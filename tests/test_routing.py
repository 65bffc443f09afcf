"""A* routes on lane graphs: continuous 1 m waypoints, correct road options, optimal, reproducible."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest
from conftest import straight_road_xodr

from vlmrl.core.errors import UserError
from vlmrl.maps import LaneGraph, RoadOption, load_map, plan_route
from vlmrl.maps.routing import LANE_CHANGE_COST_M, MIN_LANE_CHANGE_M

CHANGES = (RoadOption.CHANGELANELEFT, RoadOption.CHANGELANERIGHT)
TURNS = (RoadOption.LEFT, RoadOption.RIGHT, RoadOption.STRAIGHT)


def spawn_pairs(graph: LaneGraph, count: int, seed: int = 0) -> list[tuple[int, int]]:
    rng = np.random.default_rng(seed)
    return [
        tuple(int(k) for k in rng.choice(len(graph.spawn_points), 2, replace=False)) for _ in range(count)
    ]


def distance_to_lanes(graph: LaneGraph, xy: np.ndarray, lanes: np.ndarray) -> np.ndarray:
    """Distance of each point to the centre polyline of its own lane."""
    result = np.empty(len(xy))
    for lane in np.unique(lanes):
        mine = lanes == lane
        line = graph.lane_points(int(lane))
        a, seg = line[:-1], np.diff(line, axis=0)
        rel = xy[mine, None, :] - a[None]
        t = np.clip(np.einsum("nkd,kd->nk", rel, seg) / np.einsum("kd,kd->k", seg, seg), 0.0, 1.0)
        result[mine] = np.linalg.norm(rel - t[..., None] * seg[None], axis=2).min(axis=1)
    return result


def test_random_spawn_pairs_give_continuous_routes(lane_graph: LaneGraph) -> None:
    g = lane_graph
    for start, goal in spawn_pairs(g, 200):
        plan = plan_route(g, start, goal)
        step = np.linalg.norm(np.diff(plan.waypoints, axis=0), axis=1)
        assert step.min() >= 0.5 and step.max() <= 1.5, (start, goal)
        assert plan.length_m == pytest.approx(step.sum())
        assert np.linalg.norm(plan.waypoints[0] - g.spawn_points[start, :2]) < 0.05
        assert np.linalg.norm(plan.waypoints[-1] - g.spawn_points[goal, :2]) < 0.05
        options, lanes = plan.options, plan.lanes
        assert len(options) == len(lanes) == len(plan.yaw_rad) == len(plan.waypoints)
        changing = np.isin(options, CHANGES)
        for k in np.flatnonzero(lanes[1:] != lanes[:-1]):
            a, b = int(lanes[k]), int(lanes[k + 1])
            planned_change = b in (g.left_neighbor[a], g.right_neighbor[a]) and changing[k : k + 2].any()
            assert b in g.successors[a] or planned_change, f"route {start}->{goal} jumps from lane {a} to {b}"
        on_lane = distance_to_lanes(g, plan.waypoints, lanes)
        assert on_lane[~changing].max() < 0.05
        in_junction = g.lane_junction[lanes] >= 0
        assert np.array_equal(options[in_junction], g.lane_option[lanes[in_junction]])
        assert np.all(np.isin(options[~in_junction], (RoadOption.LANEFOLLOW, *CHANGES)))
        heading = np.arctan2(*np.diff(plan.waypoints, axis=0).T[::-1])
        assert np.all(np.cos(heading - plan.yaw_rad[:-1]) > 0.9)


def test_connector_options_follow_the_turn(lane_graph: LaneGraph) -> None:
    """In CARLA's frame (y points south) a right turn rotates the heading clockwise on the map: cross > 0."""
    g = lane_graph
    for lane in np.flatnonzero(g.lane_junction >= 0):
        line = g.lane_points(int(lane))
        u, v = line[1] - line[0], line[-1] - line[-2]
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        cross, dot = u[0] * v[1] - u[1] * v[0], float(u @ v)
        expected = (
            RoadOption.RIGHT if cross > 0.5 else RoadOption.LEFT if cross < -0.5 else RoadOption.STRAIGHT
        )
        if abs(abs(cross) - 0.5) > 0.1:
            assert g.lane_option[lane] == expected, f"connector {lane}: cross {cross:.2f}, dot {dot:.2f}"
    assert set(np.unique(g.lane_option[g.lane_junction >= 0])) <= set(TURNS)
    assert np.all(g.lane_option[g.lane_junction < 0] == RoadOption.LANEFOLLOW)


def dijkstra_cost(g: LaneGraph, start: int, goal: int) -> float:
    """The route cost model written out as a networkx graph, solved by Dijkstra."""
    lengths = g.lane_length_m
    origin = (int(g.spawn_lane[start]), float(g.spawn_s[start]))
    target = (int(g.spawn_lane[goal]), float(g.spawn_s[goal]))
    target_fraction = target[1] / lengths[target[0]]
    graph = nx.DiGraph()

    def add(a, b, cost):
        if not graph.has_edge(a, b) or graph[a][b]["weight"] > cost:
            graph.add_edge(a, b, weight=cost)

    for node, (lane, s) in [("start", origin)] + [(i, (i, 0.0)) for i in range(g.n_lanes)]:
        fraction = s / lengths[lane]
        if lane == target[0] and target[1] >= s:
            add(node, "goal", target[1] - s)
        for j in g.successors[lane]:
            add(node, j, lengths[lane] - s)
        if lengths[lane] - s < MIN_LANE_CHANGE_M:
            continue
        for side in (int(g.left_neighbor[lane]), int(g.right_neighbor[lane])):
            if side < 0:
                continue
            for j in g.successors[side]:
                add(node, j, lengths[side] * (1 - fraction) + LANE_CHANGE_COST_M)
            if side == target[0] and (target_fraction - fraction) * lengths[lane] >= MIN_LANE_CHANGE_M:
                add(node, "goal", (target_fraction - fraction) * lengths[side] + LANE_CHANGE_COST_M)
    return nx.dijkstra_path_length(graph, "start", "goal")


def test_astar_cost_equals_dijkstra(lane_graph: LaneGraph) -> None:
    for start, goal in spawn_pairs(lane_graph, 40, seed=1):
        plan = plan_route(lane_graph, start, goal)
        assert plan.cost_m == pytest.approx(dijkstra_cost(lane_graph, start, goal), abs=1e-6)
        if not np.isin(plan.options, CHANGES).any():
            assert plan.length_m == pytest.approx(plan.cost_m, rel=1e-3)


def test_same_seed_same_routes(lane_graph: LaneGraph) -> None:
    pairs = spawn_pairs(lane_graph, 20, seed=7)
    assert pairs == spawn_pairs(lane_graph, 20, seed=7)
    for start, goal in pairs:
        a, b = plan_route(lane_graph, start, goal), plan_route(lane_graph, start, goal)
        assert np.array_equal(a.waypoints, b.waypoints) and np.array_equal(a.options, b.options)


def test_route_from_poses_matches_spawn_indices(lane_graph: LaneGraph) -> None:
    g = lane_graph
    start, goal = spawn_pairs(g, 1, seed=3)[0]
    by_index = plan_route(g, start, goal)
    by_pose = plan_route(g, tuple(g.spawn_points[start]), tuple(g.spawn_points[goal][:2]))
    assert by_pose.length_m == pytest.approx(by_index.length_m, abs=0.1)


def test_lane_changes_are_planned_where_lanes_allow() -> None:
    g = load_map("multilane")  # the shipped town with two lanes each way
    assert (g.left_neighbor >= 0).any() and (g.right_neighbor >= 0).any()
    seen = set()
    for start, goal in spawn_pairs(g, 60, seed=5):
        plan = plan_route(g, start, goal)
        for option in CHANGES:
            flags = np.r_[False, plan.options == option, False].astype(np.int8)
            run_starts, run_ends = np.flatnonzero(np.diff(flags) == 1), np.flatnonzero(np.diff(flags) == -1)
            neighbour = g.left_neighbor if option == RoadOption.CHANGELANELEFT else g.right_neighbor
            for first, end in zip(run_starts, run_ends, strict=True):
                seen.add(option)
                before, after = int(plan.lanes[first - 1]), int(plan.lanes[end])
                assert neighbour[before] == after or after in g.successors[neighbour[before]]
                assert end - first >= MIN_LANE_CHANGE_M / 2
    assert seen == set(CHANGES)


def test_unreachable_goal_and_bad_spawn_index(tmp_path) -> None:
    path = tmp_path / "straight.xodr"
    path.write_text(straight_road_xodr())
    g = load_map(path)
    forward = np.flatnonzero(g.lane_lane_id[g.spawn_lane] < 0)
    backward = np.flatnonzero(g.lane_lane_id[g.spawn_lane] > 0)
    assert plan_route(g, int(forward[0]), int(forward[-1])).length_m > 10
    with pytest.raises(UserError, match="no route from spawn point"):
        plan_route(g, int(forward[0]), int(backward[0]))
    with pytest.raises(UserError, match="no route"):
        plan_route(g, int(forward[-1]), int(forward[0]))
    with pytest.raises(UserError, match="out of range"):
        plan_route(g, 0, len(g.spawn_points))
    with pytest.raises(UserError, match="spawn index or a position"):
        plan_route(g, 0, (1.0, 2.0, 3.0, 4.0))
