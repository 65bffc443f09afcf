"""Background traffic: IDM following, junction yielding, the ego as a leader, determinism, sanity runs."""

import dataclasses
import math

import numpy as np
import pytest
from conftest import MAP_CASES, shared_map_path

from vlmrl.sim.collisions import overlapping_pairs
from vlmrl.sim.idm import IdmParams, idm_accel
from vlmrl.sim.world import SimWorld

_worlds: dict = {}


def world_for(name: str) -> SimWorld:
    """One SimWorld per map for the whole module (building one takes a fraction of a second)."""
    from vlmrl.maps import load_map

    if name not in _worlds:
        source = shared_map_path(name) if name.startswith("Town") else name
        _worlds[name] = SimWorld(load_map(source), seed=0)
    return _worlds[name]


def empty_world(name: str) -> SimWorld:
    """The map's world, reset with no background traffic (scenario tests add their own vehicles)."""
    world = world_for(name)
    world.set_traffic(0)
    world.reset(0)
    return world


def chain(graph, lane: int, n: int) -> list[int]:
    """A route of n lanes starting at `lane`, always taking the first successor."""
    route = [lane]
    while len(route) < n and graph.successors[route[-1]]:
        route.append(graph.successors[route[-1]][0])
    return route


def any_overlap(snap) -> bool:
    return len(overlapping_pairs(snap.actor_xy, snap.actor_yaw_rad, snap.actor_extent)) > 0


def test_idm_accelerates_on_a_free_road_and_brakes_when_closing_in():
    p = IdmParams()
    free = idm_accel(np.array([0.0]), np.array([10.0]), np.array([np.inf]), np.array([0.0]), p)
    assert free[0] == pytest.approx(p.max_accel_ms2)
    cruising = idm_accel(np.array([10.0]), np.array([10.0]), np.array([np.inf]), np.array([0.0]), p)
    assert cruising[0] == pytest.approx(0.0, abs=1e-9)
    closing = idm_accel(np.array([10.0]), np.array([10.0]), np.array([8.0]), np.array([10.0]), p)
    assert closing[0] == -p.max_decel_ms2
    stopped_behind = idm_accel(np.array([0.0]), np.array([10.0]), np.array([p.jam_gap_m]), np.array([0.0]), p)
    assert stopped_behind[0] == pytest.approx(0.0, abs=1e-9)
    told_to_stand = idm_accel(np.array([0.0, 3.0]), np.array([0.0, 0.0]), np.full(2, np.inf), np.zeros(2), p)
    assert told_to_stand[0] == 0.0 and told_to_stand[1] == -p.max_decel_ms2  # stays parked; brakes to a stop


def test_platoon_behind_an_emergency_braking_leader_never_rear_ends():
    world = empty_world("Town02")
    graph = world.graph
    lane = int(np.argmax(np.where(graph.lane_junction < 0, graph.lane_length_m, 0.0)))
    route = chain(graph, lane, 6)
    ids = [
        world.add_vehicle(route, s, speed_ms=8.0, desired_speed_ms=8.5)
        for s in (100.0, 85.0, 70.0, 55.0, 40.0)
    ]
    speeds = []
    for step in range(int(25 / world.dt)):
        if step == int(3 / world.dt):
            world.set_desired_speed(ids[0], 0.0)  # the leader brakes as hard as it can
        snap = world.step(None)
        assert not any_overlap(snap), f"rear-end collision at step {step}"
        speeds.append(snap.actor_speed_ms.copy())
    speeds = np.array(speeds)
    assert world.stats["background_collisions"] == 0
    assert np.all(speeds[-1] < 0.1), "the platoon should have come to a stop behind the leader"
    assert np.all(speeds >= 0.0)
    lead_drop = speeds[int(3 / world.dt) + 1, 0] - speeds[int(3 / world.dt) + 2, 0]
    assert lead_drop == pytest.approx(IdmParams().max_decel_ms2 * world.dt, rel=0.05)
    order = np.argsort(snap.actor_ids)
    along = np.array([graph.nearest(snap.actor_xy[order][k : k + 1]).s[0] for k in range(5)])
    assert np.all(np.diff(along) < -(2 * 2.0 + 1.0)), "queue order kept with at least the jam gap"


def crossing_pairs(graph, limit: int) -> list[tuple[int, int]]:
    """Conflicting connector pairs that cross (different entries and exits), with a lane leading into each."""
    pairs = []
    for a, b in graph.conflicts.tolist():
        pa, pb = graph.lane_points(a), graph.lane_points(b)
        if np.linalg.norm(pa[0] - pb[0]) < 1.0 or np.linalg.norm(pa[-1] - pb[-1]) < 1.0:
            continue
        if graph.predecessors[a] and graph.predecessors[b]:
            pairs.append((a, b))
    return pairs[:limit]


@pytest.mark.parametrize("name", ["Town02", "grid_small"])
def test_two_vehicles_arriving_together_at_crossing_connectors_take_turns(name):
    world = empty_world(name)
    graph = world.graph
    pairs = crossing_pairs(graph, limit=6)
    assert pairs, "the map should have crossing connectors"
    yielded = 0
    for a, b in pairs:
        world.reset(0)  # no background traffic: empty_world set none
        ids = []
        for connector in (a, b):
            before = graph.predecessors[connector][0]
            route = [before, connector, *chain(graph, graph.successors[connector][0], 3)]
            start = max(float(graph.lane_length_m[before]) - 25.0, 0.0)
            ids.append(world.add_vehicle(route, start, speed_ms=7.0, desired_speed_ms=8.0))
        conflict_steps = 0
        entered = set()
        slowest = np.inf
        for _ in range(int(20 / world.dt)):
            snap = world.step(None)
            assert not any_overlap(snap), f"vehicles on crossing connectors {a} and {b} collided"
            lanes = set(world.traffic.fleet.path[world.traffic.fleet.active, 0].tolist())
            conflict_steps += int(a in lanes and b in lanes)
            entered |= lanes & {a, b}
            slowest = min(slowest, snap.actor_speed_ms.min())
        assert conflict_steps == 0, "both crossing connectors were occupied at once"
        assert set(ids) == set(snap.actor_ids.tolist()), "a vehicle was removed instead of yielding"
        assert entered == {a, b} and not lanes & {a, b}, "both vehicles should have crossed"
        yielded += slowest < 3.0
    assert yielded, "arriving together, someone should have had to slow down and wait"


def test_traffic_stops_behind_the_ego_and_never_hits_it():
    world = empty_world("Town02")
    graph = world.graph
    lane = int(np.argmax(np.where(graph.lane_junction < 0, graph.lane_length_m, 0.0)))
    xy, yaw = graph.lane_point(lane, 90.0)
    world.spawn_ego(float(xy[0]), float(xy[1]), math.degrees(yaw))
    world.add_vehicle(chain(graph, lane, 4), 20.0, speed_ms=8.0, desired_speed_ms=8.0)
    for _ in range(int(15 / world.dt)):
        snap = world.step(None)
        assert not snap.collisions
    gap = np.linalg.norm(snap.actor_xy[0] - snap.ego_xy) - snap.actor_extent[0, 0] - snap.ego_extent[0]
    assert snap.actor_speed_ms[0] < 0.05 and 1.0 < gap < 4.0


def test_a_vehicle_stuck_behind_the_ego_is_respawned_away_from_it():
    world = empty_world("Town02")
    graph = world.graph
    lane = int(np.argmax(np.where(graph.lane_junction < 0, graph.lane_length_m, 0.0)))
    xy, yaw = graph.lane_point(lane, 60.0)
    world.spawn_ego(float(xy[0]), float(xy[1]), math.degrees(yaw))
    first = world.add_vehicle(chain(graph, lane, 4), 53.5, speed_ms=0.0)  # bumper 1.7 m behind the ego
    timeout = world.traffic.params.stuck_timeout_s
    for _ in range(int((timeout + 2.0) / world.dt)):
        snap = world.step(None)
    assert first not in snap.actor_ids
    assert len(snap.actor_ids) == 1
    assert np.linalg.norm(snap.actor_xy[0] - snap.ego_xy) >= world.traffic.params.respawn_ego_distance_m
    assert world.stats["stuck_removals"] == 1
    assert timeout < world.stats["max_stopped_s"] <= timeout + 1.0  # checked once a second


def run_traffic(world: SimWorld, seed: int, n: int, steps: int) -> np.ndarray:
    world.reset(seed)
    world.set_traffic(n)
    return np.stack([world.step(None).actor_xy.copy() for _ in range(steps)])


def test_same_seed_same_traffic_and_other_seed_other_traffic():
    world = world_for("Town02")
    a = run_traffic(world, 7, 20, 300)
    b = run_traffic(world, 7, 20, 300)
    c = run_traffic(world, 8, 20, 300)
    np.testing.assert_array_equal(a, b)
    assert a.shape == c.shape and not np.array_equal(a, c)


def test_set_traffic_spawns_the_densities_on_distinct_spawn_points():
    world = empty_world("Town02")
    for n in (0, 20, 40):
        world.set_traffic(n)
        snap = world.step(None)
        assert len(snap.actor_ids) == n and len(set(snap.actor_ids.tolist())) == n
        if n:
            d = np.linalg.norm(snap.actor_xy[:, None] - snap.actor_xy[None], axis=-1) + np.eye(n) * 1e9
            assert d.min() > 9.0


@pytest.mark.parametrize("name", MAP_CASES)
def test_background_traffic_is_sane_for_2000_steps(name):
    world = world_for(name)
    world.reset(3)
    world.set_traffic(20)
    moved = np.zeros(20)
    for _ in range(2000):
        snap = world.step(None)
        moved += snap.actor_speed_ms[: len(moved)] * world.dt if len(snap.actor_speed_ms) == 20 else 0.0
    stats = world.stats
    assert stats["background_collisions"] / 2000 * 1000 < 0.5
    assert stats["max_stopped_s"] < 60.0
    assert stats["stuck_removals"] == 0
    assert np.mean(snap.actor_speed_ms) > 0.0
    assert moved.sum() / 20 > 200.0, "vehicles should cover real distance in 133 s"


def test_dead_end_roads_send_vehicles_off_the_map_and_bring_new_ones(tmp_path):
    from conftest import straight_road_xodr

    from vlmrl.maps import load_map

    xodr = tmp_path / "straight.xodr"
    xodr.write_text(straight_road_xodr(length_m=300.0))
    world = SimWorld(load_map(xodr), seed=0)
    world.set_traffic(3)
    seen = set()
    for _ in range(int(90 / world.dt)):
        snap = world.step(None)
        assert not any_overlap(snap)
        seen |= set(snap.actor_ids.tolist())
    assert world.stats["respawns"] > 0 and len(seen) > 3, "vehicles reaching a dead end should be replaced"
    assert world.stats["stuck_removals"] == 0


def test_nobody_enters_a_junction_whose_exit_is_blocked():
    world = empty_world("Town02")
    graph = world.graph
    connector = crossing_pairs(graph, limit=1)[0][0]
    before, exit_lane = graph.predecessors[connector][0], graph.successors[connector][0]
    blocker = world.add_vehicle(chain(graph, exit_lane, 3), 3.0, desired_speed_ms=0.0)
    start = max(float(graph.lane_length_m[before]) - 25.0, 0.0)
    world.add_vehicle([before, connector, *chain(graph, exit_lane, 3)], start, speed_ms=7.0)
    fleet = world.traffic.fleet
    for _ in range(int(10 / world.dt)):
        world.step(None)
        assert connector not in fleet.path[fleet.active, 0].tolist(), "entered a junction it cannot leave"
    world.set_desired_speed(blocker, 8.0)
    entered = False
    for _ in range(int(15 / world.dt)):
        snap = world.step(None)
        assert not any_overlap(snap)
        entered |= connector in fleet.path[fleet.active, 0].tolist()
    assert entered, "once the exit cleared, the waiting vehicle should have crossed"


def test_growing_the_fleet_keeps_every_slot_array_and_new_slots_start_empty():
    from vlmrl.sim.traffic.fleet import PARKED_XY, SLOT_FIELDS, Fleet

    fleet = Fleet.empty(2)
    names = [f.name for f in SLOT_FIELDS]
    assert len(names) > 20
    for k, name in enumerate(names):
        array = getattr(fleet, name)
        array[...] = True if array.dtype == bool else k + 2
    grown, empty = fleet.grown(3), Fleet.empty(3)
    for name in names:
        np.testing.assert_array_equal(getattr(grown, name)[:2], getattr(fleet, name), err_msg=name)
        np.testing.assert_array_equal(getattr(grown, name)[2:], getattr(empty, name), err_msg=name)
    grown.clear(1)
    assert not grown.active[1] and grown.ids[1] == -1 and grown.held[1].max() == -1
    assert grown.xy[1, 0] == PARKED_XY + 10.0 and grown.path[1, 0] == grown.path[0, 0]


def test_a_traffic_step_reports_typed_events():
    from vlmrl.sim.traffic import TrafficEvents

    world = world_for("grid_small")
    world.reset(0)
    world.set_traffic(5)
    events = world.traffic.step(world.dt, world.time_s + world.dt, world.rng, None)
    assert isinstance(events, TrafficEvents)
    assert isinstance(events.crashes, tuple) and isinstance(events.ego_contacts, tuple)
    with pytest.raises(dataclasses.FrozenInstanceError):
        events.respawned = 1
