"""Shipped towns: they load in carla.Map, are sized like CARLA's towns, connected, continuous and reproducible."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import carla
import networkx as nx
import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.core.errors import UserError
from vlmrl.maps.generate import TOWN_NAMES, TOWNS, generate_towns, town_xodr

TOWNS_DIR = Path(__file__).resolve().parents[1] / "vlmrl" / "maps" / "towns"
TRAFFIC_LIGHT = "1000001"


@dataclass(frozen=True)
class Expected:
    junctions: int
    four_way: int
    extent_m: tuple[float, float]  # range of both bounding-box sides
    waypoints: tuple[int, int]  # driving waypoints at 1 m
    lanes_per_direction: int


# CARLA: Town02 ~200 x 200 m, 8 junctions, 2,972 waypoints; Town01 ~400 x 330 m, 12 junctions, 6,461.
EXPECTED = {
    "grid_small": Expected(8, 2, (150.0, 250.0), (2500, 4000), 1),
    "grid_large": Expected(12, 2, (300.0, 450.0), (5500, 8000), 1),
    "multilane": Expected(8, 2, (200.0, 400.0), (6000, 10000), 2),
}

Lane = tuple[int, int, int]  # road id, lane section id, lane id


def lane_of(w: carla.Waypoint) -> Lane:
    return (w.road_id, w.section_id, w.lane_id)


@dataclass
class Town:
    map: carla.Map
    topology: list[tuple[carla.Waypoint, carla.Waypoint]]
    waypoints: list[carla.Waypoint]


_loaded: dict[str, Town] = {}


def load(name: str) -> Town:
    """carla.Map of a shipped town (or of a CARLA town from shared), parsed once per test session."""
    if name not in _loaded:
        path = TOWNS_DIR / f"{name}.xodr" if name in TOWN_NAMES else shared_map_path(name)
        m = carla.Map(name, path.read_text())
        _loaded[name] = Town(m, m.get_topology(), m.generate_waypoints(1.0))
    return _loaded[name]


def junction_arms(town: Town) -> dict[int, set[tuple[int, int]]]:
    """Per junction id, the (incoming road, outgoing road) pair of each of its connector lanes."""
    pairs: dict[int, set[tuple[int, int]]] = {}
    for w in town.waypoints:
        if w.is_junction:
            junction = w.get_junction()
            if junction.id not in pairs:
                pairs[junction.id] = {
                    (entry.previous(0.5)[0].road_id, exit_.next(0.5)[0].road_id)
                    for entry, exit_ in junction.get_waypoints(carla.LaneType.Driving)
                }
    return pairs


def lane_graph(town: Town, with_lane_changes: bool) -> nx.DiGraph:
    """Lanes as nodes, topology successors (and optionally permitted same-direction lane changes) as edges."""
    graph = nx.DiGraph()
    for a, b in town.topology:
        graph.add_edge(lane_of(a), lane_of(b))
    if with_lane_changes:
        for w in town.waypoints:
            if w.is_junction:
                continue
            for allowed, neighbour in (
                (carla.LaneChange.Left, w.get_left_lane()),
                (carla.LaneChange.Right, w.get_right_lane()),
            ):
                if w.lane_change in (allowed, carla.LaneChange.Both) and neighbour is not None:
                    assert neighbour.lane_id * w.lane_id > 0, "lane change into the opposing lane"
                    graph.add_edge(lane_of(w), lane_of(neighbour))
    return graph


def test_generator_reproduces_shipped_files(tmp_path: Path) -> None:
    assert sorted(p.stem for p in TOWNS_DIR.glob("*.xodr")) == sorted(TOWN_NAMES)
    paths = generate_towns(tmp_path)
    assert [p.name for p in paths] == [f"{n}.xodr" for n in TOWN_NAMES]
    for path in paths:
        assert path.read_bytes() == (TOWNS_DIR / path.name).read_bytes(), f"{path.name} differs from shipped"
    assert generate_towns(tmp_path / "again", ["multilane"])[0].read_bytes() == town_xodr("multilane")


def test_unknown_town_is_a_user_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="unknown town 'nowhere'"):
        generate_towns(tmp_path, ["nowhere"])


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_size_junctions_and_lanes(name: str) -> None:
    town, want = load(name), EXPECTED[name]
    assert town.topology
    assert all(w.lane_type == carla.LaneType.Driving for w in town.waypoints)
    assert all(w.lane_type == carla.LaneType.Driving for pair in town.topology for w in pair)
    assert want.waypoints[0] <= len(town.waypoints) <= want.waypoints[1]
    xy = np.array([(w.transform.location.x, w.transform.location.y) for w in town.waypoints])
    for side in xy.max(axis=0) - xy.min(axis=0):
        assert want.extent_m[0] <= side <= want.extent_m[1]
    arms = {j: {road_in for road_in, _ in pairs} for j, pairs in junction_arms(town).items()}
    assert len(arms) == want.junctions
    assert (
        sorted(len(a) for a in arms.values()) == [3] * (want.junctions - want.four_way) + [4] * want.four_way
    )
    lanes_each_way = {abs(w.lane_id) for w in town.waypoints if not w.is_junction}
    assert lanes_each_way == set(range(1, want.lanes_per_direction + 1))


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_junctions_offer_every_turn_but_u_turns(name: str) -> None:
    town = load(name)
    for junction, pairs in junction_arms(town).items():
        arms = {road_in for road_in, _ in pairs}
        assert pairs == {(a, b) for a in arms for b in arms if a != b}, f"junction {junction}"
    n = TOWNS[name].lanes_per_direction
    for w in town.waypoints:
        if w.is_junction and w.s < 1.0:
            ends = w.next_until_lane_end(0.5)
            turn = (ends[-1].transform.rotation.yaw - w.transform.rotation.yaw + 180.0) % 360.0 - 180.0
            assert min(abs(turn - t) for t in (-90.0, 0.0, 90.0)) < 1.0, f"connector {w.road_id} turns {turn}"
            lane_in = abs(w.previous(0.5)[0].lane_id)
            if turn < -45.0:
                assert lane_in == 1, "left turns start from the inner lane"
            elif turn > 45.0:
                assert lane_in == n, "right turns start from the outer lane"


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_successor_continuity(name: str) -> None:
    town = load(name)
    successors: dict[Lane, set[tuple[int, int]]] = {}
    for a, b in town.topology:
        successors.setdefault(lane_of(a), set()).add((b.road_id, b.lane_id))
    for a, b in town.topology:
        end = a.next_until_lane_end(0.5)[-1]
        assert end.transform.location.distance(b.transform.location) < 0.1
        yaw_step = (b.transform.rotation.yaw - end.transform.rotation.yaw + 180.0) % 360.0 - 180.0
        assert abs(yaw_step) < 1.0
        assert {(n.road_id, n.lane_id) for n in end.next(0.5)} == successors[lane_of(a)]


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_strongly_connected(name: str) -> None:
    town = load(name)
    lanes = {lane_of(w) for w in town.waypoints}
    graph = lane_graph(town, with_lane_changes=TOWNS[name].lanes_per_direction > 1)
    assert set(graph.nodes) == lanes
    assert nx.is_strongly_connected(graph)
    assert all(graph.out_degree(lane) >= 1 for lane in lane_graph(town, with_lane_changes=False))


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_lane_changes_only_between_lanes_of_one_direction(name: str) -> None:
    town = load(name)
    changes = {w.lane_change for w in town.waypoints if not w.is_junction}
    if TOWNS[name].lanes_per_direction == 1:
        assert changes == {carla.LaneChange.NONE}
    else:
        assert changes == {carla.LaneChange.Left, carla.LaneChange.Right}
    assert all(w.lane_change == carla.LaneChange.NONE for w in town.waypoints if w.is_junction)


@pytest.mark.parametrize("name", (*TOWN_NAMES, "Town02"))
def test_drives_on_the_right_like_carla(name: str) -> None:
    town = load(name)
    checked = 0
    for w in town.waypoints:
        other = w.get_left_lane()
        if w.is_junction or other is None or other.lane_id * w.lane_id > 0:
            continue
        yaw = math.radians(w.transform.rotation.yaw)
        right = np.array([-math.sin(yaw), math.cos(yaw)])  # CARLA frame: y points right of x
        to_other = np.array(
            [
                other.transform.location.x - w.transform.location.x,
                other.transform.location.y - w.transform.location.y,
            ]
        )
        assert to_other @ right < 0, f"oncoming lane right of road {w.road_id} lane {w.lane_id}"
        checked += 1
    assert checked > 1000


@pytest.mark.parametrize("name", TOWN_NAMES)
def test_traffic_lights_face_the_lanes_entering_4_way_junctions(name: str) -> None:
    town = load(name)
    lights = {lm.id for lm in town.map.get_all_landmarks() if lm.type == TRAFFIC_LIGHT}
    assert len(lights) == 4 * EXPECTED[name].four_way
    seen = {
        lm.id
        for w in town.waypoints
        if not w.is_junction
        for lm in w.get_landmarks(20.0)
        if lm.type == TRAFFIC_LIGHT
    }
    assert seen == lights
