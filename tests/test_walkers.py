"""Pedestrians: walkways from the maps (vlmrl.maps.sidewalks) and walkers in the simulator (sim.walkers)."""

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


def test_a_crosswalk_object_is_where_the_road_is_crossed(tmp_path):
    from conftest import straight_road_xodr

    corners = "".join(
        f'<cornerLocal u="{u}" v="{v}" z="0"/>' for u, v in ((-1.5, -4), (1.5, -4), (1.5, 4), (-1.5, 4))
    )
    crosswalk = (
        '<objects><object type="crosswalk" id="7" s="30" t="0" zOffset="0" hdg="0" roll="0" pitch="0" '
        f'orientation="none" length="8" width="3" name="crosswalk"><outline>{corners}</outline></object></objects>'
    )
    path = tmp_path / "crosswalk.xodr"
    path.write_text(straight_road_xodr().replace("</lanes>", "</lanes>" + crosswalk))
    graph = load_map(path)
    crossings = np.flatnonzero(graph.walk_crossing)
    assert len(crossings) == 1
    line = _walkway(graph, int(crossings[0]))
    # Across the two 3.5 m lanes at s = 30, from one road-edge walkway (1.5 m beyond the edge) to the other.
    np.testing.assert_allclose(line[:, 0], 30.0, atol=0.05)
    np.testing.assert_allclose(sorted([line[0, 1], line[-1, 1]]), [-5.0, 5.0], atol=0.3)


# ----------------------------------------------------------------------------------------- walkers


def _town02_world(**kwargs):
    from vlmrl.sim.world import SimWorld

    return SimWorld(_graph("Town02"), seed=0, **kwargs)


def _crossing_and_approach(world):
    """A Town02 crossing, a junction connector starting under it, the lane leading into that connector,
    and where along the crossing (m) the connector's centre line meets it."""
    graph = world.graph
    world.add_walker(int(np.flatnonzero(~graph.walk_crossing)[0]), 0.0, speed_ms=0.0)  # builds the network
    net = world.walkers.net
    crossing = int(np.flatnonzero(graph.walk_crossing)[0])
    for h in range(net.hit_start[crossing], net.hit_start[crossing + 1]):
        connector = int(net.hit_lane[h])
        if net.hit_lane_s[h] < 3.0 and graph.predecessors[connector]:
            world.set_pedestrians(0)
            return crossing, connector, graph.predecessors[connector][0], float(net.hit_edge_s[h])
    raise AssertionError("no connector starts under the crossing")


def _car_past(world, vehicle_id: int, lane: int, lane_s: float) -> bool:
    """Whether the vehicle's rear has passed the point lane_s of a lane on its path (or left that lane)."""
    fleet = world.traffic.fleet
    slot = int(np.flatnonzero(fleet.ids == vehicle_id)[0])
    columns = np.flatnonzero(fleet.path[slot] == lane)
    if columns.size == 0:
        return True
    along = fleet.path_start[slot, columns[0]] + lane_s - fleet.s[slot]
    return bool(along < -fleet.extent[slot, 0])


def test_a_walker_crosses_an_empty_road_to_the_sidewalk_on_the_other_side():
    world = _town02_world()
    crossing, *_ = _crossing_and_approach(world)
    walker = world.add_walker(crossing, 0.0, forward=True, speed_ms=1.2)
    net = world.walkers.net
    far_end = world.graph.walk_points[world.graph.walk_start[crossing + 1] - 1]
    seconds = net.length[crossing] / 1.2
    for _ in range(int(seconds / world.dt) + 2):
        snap = world.step(None)
    index = int(np.flatnonzero(snap.walker_ids == walker)[0])
    assert np.linalg.norm(snap.walker_xy[index] - far_end) < 0.5
    assert not net.crossing[world.walkers.edge[index]]  # on a sidewalk again


def test_a_walker_waits_at_the_kerb_for_a_car_that_could_not_stop_then_crosses(monkeypatch):
    import vlmrl.sim.walkers as walkers_module

    monkeypatch.setattr(walkers_module, "CROSS_PROBABILITY", 1.0)

    def run(with_walker: bool):
        world = _town02_world()
        crossing, connector, approach, _ = _crossing_and_approach(world)
        graph, start_node = world.graph, int(world.graph.walk_nodes[crossing, 0])
        # A walker on a sidewalk 1 m before the node where the crossing starts: there in under a second.
        sidewalk = next(
            int(e)
            for e in np.flatnonzero((graph.walk_nodes == start_node).any(1))
            if not graph.walk_crossing[e]
        )
        ends_here = bool(graph.walk_nodes[sidewalk, 1] == start_node)
        length = float(np.linalg.norm(np.diff(_walkway(graph, sidewalk), axis=0), axis=1).sum())
        walker = world.add_walker(sidewalk, length - 1.0 if ends_here else 1.0, forward=ends_here)
        if not with_walker:
            world.set_pedestrians(0)
        net = world.walkers.net
        under = next(
            h
            for h in range(net.hit_start[crossing], net.hit_start[crossing + 1])
            if net.hit_lane[h] == connector
        )
        car = world.add_vehicle([approach, connector], graph.lane_length_m[approach] - 16.0, speed_ms=8.0)
        waited, past_when_entered, crossed, speeds = 0.0, None, False, []
        for _ in range(int(20.0 / world.dt)):
            snap = world.step(None)
            speeds.append(
                float(snap.actor_speed_ms[snap.actor_ids == car][0]) if car in snap.actor_ids else -1.0
            )
            if not with_walker:
                continue
            w = int(np.flatnonzero(snap.walker_ids == walker)[0])
            waited += world.dt * (world.walkers.target[w] == crossing)
            on_crossing = world.walkers.edge[w] == crossing
            if past_when_entered is None and on_crossing:
                gone = car not in snap.actor_ids
                past_when_entered = gone or _car_past(world, car, connector, float(net.hit_lane_s[under]))
            crossed |= past_when_entered is not None and not on_crossing
        return waited, past_when_entered, crossed, speeds, world.stats["walker_hits"]

    waited, past_when_entered, crossed, speeds, hits = run(True)
    assert waited > 0.5  # it stood at the kerb while the car came
    assert past_when_entered  # stepped out only behind it
    assert crossed and hits == 0
    assert speeds == run(False)[3]  # the car never braked for it


def test_a_background_car_stops_for_a_walker_on_the_crossing_and_goes_on_after_it():
    world = _town02_world()
    crossing, connector, approach, along_crossing = _crossing_and_approach(world)
    # A slow walker on the crossing 1 m before the car's lane, walking across it (3 m to clear it: 7.5 s).
    walker = world.add_walker(crossing, along_crossing - 1.0, forward=True, speed_ms=0.4)
    car = world.add_vehicle([approach, connector], world.graph.lane_length_m[approach] - 30.0, speed_ms=8.0)
    stopped, min_gap = False, np.inf
    for _ in range(int(25.0 / world.dt)):
        snap = world.step(None)
        w = int(np.flatnonzero(snap.walker_ids == walker)[0])
        if car in snap.actor_ids:
            c = int(np.flatnonzero(snap.actor_ids == car)[0])
            stopped |= snap.actor_speed_ms[c] < 0.1
            min_gap = min(min_gap, float(np.linalg.norm(snap.actor_xy[c] - snap.walker_xy[w])))
    assert stopped
    assert min_gap > world.traffic.fleet.extent[0, 0]  # it stood clear of the walker
    assert car not in snap.actor_ids or _car_past(
        world, car, connector, float(world.walkers.net.hit_lane_s[world.walkers.net.hit_start[crossing]])
    )
    assert world.stats["walker_hits"] == 0


def test_an_ego_driven_into_a_walker_reports_a_pedestrian_collision_with_its_id():
    from vlmrl.core.state import CollisionKind
    from vlmrl.core.world import VehicleControl

    world = _town02_world()
    crossing, _, approach, along_crossing = _crossing_and_approach(world)
    walker = world.add_walker(crossing, along_crossing, speed_ms=0.0)  # standing in the ego's way
    length = world.graph.lane_length_m[approach]
    xy, yaw = world.graph.lane_point(approach, length - 15.0)
    world.spawn_ego(float(xy[0]), float(xy[1]), float(np.degrees(yaw)))
    events = []
    for _ in range(int(6.0 / world.dt)):
        events = world.step(VehicleControl(throttle=0.6)).collisions
        if events:
            break
    assert [(e.other_id, e.other_kind) for e in events] == [(walker, int(CollisionKind.PEDESTRIAN))]
    assert walker >= 1_000_000 and events[0].speed_kmh > 10.0


def _kerb_walker(world, crossing: int, end: int) -> int:
    """A walker on a sidewalk 1 m before end (0: first, 1: last point) of a crossing, walking to it."""
    graph = world.graph
    node = int(graph.walk_nodes[crossing, end])
    at_node = np.flatnonzero((graph.walk_nodes == node).any(1))
    sidewalk = next(int(e) for e in at_node if not graph.walk_crossing[e])
    ends_here = bool(graph.walk_nodes[sidewalk, 1] == node)
    length = float(np.linalg.norm(np.diff(_walkway(graph, sidewalk), axis=0), axis=1).sum())
    return world.add_walker(sidewalk, length - 1.0 if ends_here else 1.0, forward=ends_here)


@pytest.mark.parametrize("delay_s", [0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
def test_walkers_never_step_in_front_of_an_ego_that_drives_through_at_30_kmh(monkeypatch, delay_s):
    import vlmrl.sim.walkers as walkers_module
    from vlmrl.core.state import CollisionKind
    from vlmrl.core.world import VehicleControl

    monkeypatch.setattr(walkers_module, "CROSS_PROBABILITY", 1.0)
    world = _town02_world()
    crossing, _, approach, along_crossing = _crossing_and_approach(world)
    net_length = float(np.linalg.norm(np.diff(_walkway(world.graph, crossing), axis=0), axis=1).sum())
    near_end = 0 if along_crossing < net_length / 2 else 1  # the kerb closest to the ego's lane
    xy, yaw = world.graph.lane_point(approach, world.graph.lane_length_m[approach] - 40.0)
    snap = world.spawn_ego(float(xy[0]), float(xy[1]), float(np.degrees(yaw)))
    walker, pedestrian_hits, crossed = None, 0, False
    for k in range(int(9.0 / world.dt)):
        if walker is None and k * world.dt >= delay_s:
            walker = _kerb_walker(world, crossing, near_end)
        throttle = float(np.clip(0.5 * (8.3 - snap.ego_speed_ms), 0.0, 1.0))
        snap = world.step(VehicleControl(throttle=throttle))  # the ego never brakes for anyone
        pedestrian_hits += sum(e.other_kind == int(CollisionKind.PEDESTRIAN) for e in snap.collisions)
        if walker is not None:
            crossed |= bool(world.walkers.edge[np.flatnonzero(world.walkers.ids == walker)[0]] == crossing)
    assert pedestrian_hits == 0
    assert crossed  # it did cross, before or after the ego


@pytest.mark.parametrize("trigger_m", [14.0, 22.0])
def test_a_heedless_walker_steps_out_in_front_of_the_ego_an_attentive_one_waits(trigger_m):
    from vlmrl.core.state import CollisionKind
    from vlmrl.core.world import VehicleControl

    def drive(heedless: bool) -> tuple[list[int], int, float]:
        world = _town02_world()
        _, _, approach, _ = _crossing_and_approach(world)
        length = world.graph.lane_length_m[approach]
        at, yaw = world.graph.lane_point(approach, length - 15.0)
        right = np.array([-np.sin(yaw), np.cos(yaw)])
        xy, start_yaw = world.graph.lane_point(approach, length - 60.0)
        snap = world.spawn_ego(float(xy[0]), float(xy[1]), float(np.degrees(start_yaw)))
        walker, partners = None, []
        for _ in range(int(16.0 / world.dt)):
            if walker is None and snap.ego_speed_ms > 7.0 and np.linalg.norm(snap.ego_xy - at) < trigger_m:
                # Across the ego's lane mid-block, from 3 m right of its centre line to 6 m left of it.
                path = np.stack([at + 3.0 * right, at - 6.0 * right])
                walker = world.add_crossing_walker(path, speed_ms=1.5, heedless=heedless)
            throttle = float(np.clip(0.5 * (8.3 - snap.ego_speed_ms), 0.0, 1.0))
            snap = world.step(VehicleControl(throttle=throttle))  # the ego never brakes
            partners += [e.other_id for e in snap.collisions if e.other_kind == int(CollisionKind.PEDESTRIAN)]
        assert walker is not None
        w = int(np.flatnonzero(snap.walker_ids == walker)[0])
        return partners, walker, float(np.linalg.norm(snap.walker_xy[w] - (at - 6.0 * right)))

    partners, walker, _ = drive(heedless=True)
    assert partners and set(partners) == {walker}
    partners, _, left_to_go = drive(heedless=False)
    assert partners == [] and left_to_go < 0.1  # it let the ego pass, then crossed and stands at the end


def test_walkers_are_seeded_and_leave_the_vehicles_streams_alone():
    from vlmrl.sim.world import SimWorld

    def trace(n_walkers: int, seed: int):
        world = SimWorld(_graph("Town02"), seed=seed)
        world.set_traffic(20)
        world.set_pedestrians(n_walkers)
        world.reset(seed)
        first = world.step(None)
        for _ in range(150):
            snap = world.step(None)
        return first, snap

    first_a, a = trace(30, 3)
    first_b, b = trace(30, 3)
    np.testing.assert_array_equal(a.walker_xy, b.walker_xy)
    np.testing.assert_array_equal(a.actor_xy, b.actor_xy)
    assert len(a.walker_ids) == 30 and len(set(a.walker_ids.tolist()) & set(a.actor_ids.tolist())) == 0
    assert not np.array_equal(trace(30, 4)[1].walker_xy, a.walker_xy)
    first_none, _ = trace(0, 3)
    np.testing.assert_array_equal(first_none.actor_xy, first_a.actor_xy)  # the same vehicles spawned
    assert first_none.walker_xy.shape == (0, 2)


def test_set_pedestrians_refuses_a_negative_count():
    with pytest.raises(ValueError, match="n_walkers"):
        _town02_world().set_pedestrians(-1)


def test_no_background_vehicle_hits_a_walker_on_town02_with_20_vehicles_and_30_walkers():
    world = _town02_world()
    world.set_traffic(20)
    world.set_pedestrians(30)
    crossed = set()
    for _ in range(3000):
        world.step(None)
        on = world.walkers.net.crossing[world.walkers.edge] & (world.walkers.target < 0)
        crossed.update(world.walkers.ids[on].tolist())
    assert len(crossed) >= 10  # walkers did cross roads among the cars
    assert world.stats["walker_hits"] == 0
    assert world.stats["background_collisions"] == 0


@pytest.mark.carla
def test_carla_world_walkers_spawn_walk_respawn_on_reset_and_go_on_close():
    """Against a real CARLA server (VLMRL_CARLA_HOST, as tests/test_carla_server.py); skipped without one."""
    server = pytest.importorskip("test_carla_server")
    if not server.HOST or server.answers(server.HOST, server.PORT, 5.0) is None:
        pytest.skip("no CARLA server (set VLMRL_CARLA_HOST) to spawn walkers on")
    world = server.open_world()
    try:
        world.set_pedestrians(5)
        for _ in range(30):
            snap = world.step(None)
        ids = snap.walker_ids.tolist()
        assert 0 < len(ids) <= 5 and not set(ids) & set(snap.actor_ids.tolist())
        assert snap.walker_xy.shape == (len(ids), 2) and np.all(snap.walker_extent > 0.0)
        assert snap.walker_speed_ms.max() > 0.0  # their controllers walk them
        world.reset(1)
        assert 0 < len(world.step(None).walker_ids) <= 5  # the same number asked for again
        assert server.live(ids) == []  # the old ones (and their controllers) destroyed
        ours = world.actors.ids()
    finally:
        world.close()
    assert server.live(ours) == []
