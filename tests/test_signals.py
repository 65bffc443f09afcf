"""Traffic lights: groups from the maps' controllers, CARLA's cycle and seeded offsets, background vehicles
stopping at red stop lines and going on green, yellow, no red-light runs, determinism, lights off."""

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.core.world import SignalState
from vlmrl.maps import load_map
from vlmrl.sim.signals import GREEN_S, RED_S, STAGE_S, YELLOW_S, SignalCycle
from vlmrl.sim.world import SimWorld

RED, YELLOW, GREEN = int(SignalState.RED), int(SignalState.YELLOW), int(SignalState.GREEN)
_graphs: dict = {}


def graph_of(name: str):
    if name not in _graphs:
        _graphs[name] = load_map(shared_map_path(name) if name.startswith("Town") else name)
    return _graphs[name]


def light(graph, signal_id: str) -> int:
    return int(np.flatnonzero(graph.signal_ids == signal_id)[0])


def governed(graph, signal: int) -> list[int]:
    return sorted(graph.signal_lanes[graph.signal_lanes[:, 0] == signal, 1].tolist())


def test_town02_groups_are_its_controllers_in_each_junctions_turn_order():
    g = graph_of("Town02")
    # 24 lights (CARLA lists each twice among its landmarks: the signal and its reference on the
    # connector), one per controller, 3 controllers in each of the 8 junctions.
    assert len(g.signals) == 24 and len(np.unique(g.signal_group)) == 24
    junctions, per_junction = np.unique(g.signal_junction, return_counts=True)
    assert len(junctions) == 8 and set(per_junction.tolist()) == {3}
    # Hand-checked in Town02.xodr: junction 20 lists controllers 480, 481, 482 (sequence 0, 1, 2),
    # which control signals 457, 456 and 458.
    turn = [light(g, "457"), light(g, "456"), light(g, "458")]
    assert g.signal_junction[turn].tolist() == [20, 20, 20]
    assert np.all(np.diff(g.signal_group[turn]) == 1)
    # Each light governs entering the two connectors of its approach (a T junction), none other.
    for signal in turn:
        lanes = governed(g, signal)
        assert len(lanes) == 2 and set(g.lane_junction[lanes].tolist()) == {20}
        approach = {p for lane in lanes for p in g.predecessors[lane]}
        assert len(approach) == 1 and g.lane_junction[approach.pop()] == -1
    assert len(g.signal_lanes) == 48 and np.all(g.lane_junction[g.signal_lanes[:, 1]] >= 0)
    t1 = graph_of("Town01")
    assert len(t1.signals) == 36 and len(np.unique(t1.signal_group)) == 36
    assert len(np.unique(t1.signal_junction)) == 12 and len(t1.signal_lanes) == 72


def test_a_generated_towns_lights_govern_the_connectors_of_their_approach():
    g = graph_of("grid_small")
    assert np.all(g.lane_junction[g.signal_lanes[:, 1]] >= 0)
    for signal in range(len(g.signals)):
        approach = {p for lane in governed(g, signal) for p in g.predecessors[lane]}
        assert len(approach) == 1  # the lane the light stands beside, which leads into the junction
    # Without controllers each light is a group of its own: 4 turns in each 4-way junction.
    assert set(np.unique(g.signal_junction, return_counts=True)[1].tolist()) == {4}


def test_the_cycle_carla_timings_one_group_at_a_time_and_all_red_between():
    g = graph_of("Town02")
    cycle = SignalCycle(g)
    assert (GREEN_S, YELLOW_S, RED_S) == (10.0, 3.0, 2.0)
    assert np.all(cycle.cycle_s == 3 * STAGE_S)
    cycle.offset_s[:] = 0.0
    first, second, third = light(g, "457"), light(g, "456"), light(g, "458")
    expected = {  # time s -> states of the junction's three lights, in turn order
        0.0: (GREEN, RED, RED),
        9.9: (GREEN, RED, RED),
        10.1: (YELLOW, RED, RED),
        13.1: (RED, RED, RED),  # all red: the clearance before the next group's green
        15.1: (RED, GREEN, RED),
        25.1: (RED, YELLOW, RED),
        30.1: (RED, RED, GREEN),
        44.9: (RED, RED, RED),
        45.1: (GREEN, RED, RED),
    }
    for time_s, states in expected.items():
        assert tuple(cycle.states(time_s)[[first, second, third]].tolist()) == states, time_s
    # At most one group of a junction is not red at any time.
    for time_s in np.arange(0.0, 90.0, 0.25):
        states = cycle.states(time_s)
        for j in range(cycle.n_junctions):
            assert (states[cycle.junction == j] != RED).sum() <= 1


def test_phase_offsets_per_junction_are_seeded():
    cycle = SignalCycle(graph_of("Town02"))
    cycle.reset(3)
    offsets = cycle.offset_s.copy()
    assert np.all((offsets >= 0.0) & (offsets < cycle.cycle_s)) and len(np.unique(offsets)) == 8
    cycle.reset(4)
    assert not np.allclose(cycle.offset_s, offsets)
    cycle.reset(3)
    assert np.array_equal(cycle.offset_s, offsets)


def lit_world(name: str = "Town02", seed: int = 0) -> SimWorld:
    world = SimWorld(graph_of(name), seed=seed, traffic_lights=True)
    world.set_traffic(0)
    return world


def approach_to(graph, signal: int) -> tuple[int, int]:
    """(approach lane, connector) of one of the light's connectors."""
    connector = governed(graph, signal)[0]
    return graph.predecessors[connector][0], connector


def test_a_background_car_stops_at_the_red_stop_line_and_goes_on_green():
    world = lit_world()
    g = world.graph
    signal = light(g, "457")  # its group is green first in its junction's cycle
    approach, connector = approach_to(g, signal)
    world.lights.offset_s[:] = STAGE_S  # its junction starts at the second group's green: 30 s of red
    start_s = g.lane_length_m[approach] - 45.0
    vid = world.add_vehicle([approach, connector], start_s, speed_ms=8.0)
    slot = int(np.flatnonzero(world.traffic.fleet.ids == vid)[0])
    fleet = world.traffic.fleet
    line_xy = g.points[g.lane_start[connector]]
    went_at = None
    for _ in range(int(40 / world.dt)):
        snap = world.step(None)
        state = snap.signals[signal]
        on_connector = fleet.path[slot, 0] == connector
        if state == RED:
            assert not on_connector and fleet.s[slot] + fleet.extent[slot, 0] < g.lane_length_m[approach]
        if world.time_s > 20.0 and state == RED:  # long stopped at the line
            front = snap.actor_xy[0] + fleet.extent[slot, 0] * np.array(
                [np.cos(fleet.yaw[slot]), np.sin(fleet.yaw[slot])]
            )
            assert snap.actor_speed_ms[0] < 0.05
            assert 0.0 < np.linalg.norm(line_xy - front) < 2.5, "it should wait right at the stop line"
        if state == GREEN and went_at is None and snap.actor_speed_ms[0] > 1.0:
            went_at = world.time_s
    assert went_at is not None and 30.0 < went_at < 33.0, went_at  # green at 30 s, moving at once
    assert fleet.path[slot, 0] != approach, "it should have driven into the junction on green"
    assert world.stats["red_light_runs"] == 0 and world.stats["max_stopped_s"] < 1.0  # waiting is no jam


def test_on_yellow_a_car_that_can_stop_stops_and_one_too_close_goes():
    world = lit_world()
    g = world.graph
    signal = light(g, "457")
    approach, connector = approach_to(g, signal)
    world.lights.offset_s[:] = GREEN_S  # yellow from the start, for 3 s
    # Fronts about 18 m and 5 m before the line at 8 m/s (half lengths are 2.1 to 2.7 m): both would
    # cross within the yellow; the first can still stop braking comfortably (12.8 m), the second cannot.
    end = g.lane_length_m[approach]
    far = world.add_vehicle([approach, connector], end - 20.5, speed_ms=8.0, desired_speed_ms=8.0)
    near = world.add_vehicle([approach, connector], end - 7.5, speed_ms=8.0, desired_speed_ms=8.0)
    fleet = world.traffic.fleet
    slot_far, slot_near = (int(np.flatnonzero(fleet.ids == v)[0]) for v in (far, near))
    for _ in range(int(3 / world.dt) - 1):
        snap = world.step(None)
        assert snap.signals[signal] == YELLOW
    assert fleet.path[slot_near, 0] == connector, "too close to stop comfortably at yellow: it goes on"
    assert fleet.path[slot_far, 0] == approach and fleet.speed[slot_far] < 2.0, "it stops for the yellow"
    assert world.stats["red_light_runs"] == 0


def test_a_grant_won_on_green_is_given_back_when_the_car_stops_for_yellow():
    world = lit_world()
    g = world.graph
    signal = light(g, "457")
    approach, connector = approach_to(g, signal)
    world.lights.offset_s[:] = GREEN_S - 2.0  # yellow in 2 s
    vid = world.add_vehicle([approach, connector], g.lane_length_m[approach] - 34.0, speed_ms=8.0)
    world.set_desired_speed(vid, 8.0)
    fleet = world.traffic.fleet
    slot = int(np.flatnonzero(fleet.ids == vid)[0])
    held_on_green = False
    for _ in range(int(8 / world.dt)):
        snap = world.step(None)
        held = connector in fleet.held[slot].ravel().tolist()
        if snap.signals[signal] == GREEN:
            held_on_green |= held
        else:
            assert not held, "a car stopping for the light must not keep the crossing reserved"
    assert held_on_green, "the crossing should have been granted while green"
    assert fleet.path[slot, 0] == approach and fleet.speed[slot] < 0.5


def entries_by_light_state(world: SimWorld, steps: int) -> tuple[np.ndarray, int]:
    """How often a vehicle's front crossed a stop line, by the light's state then (found from the
    vehicles' lanes and positions, not from the simulator's own counter), and the number of steps with
    a vehicle standing at a red line."""
    g = world.graph
    lane_signal = np.full(g.n_lanes, -1)
    lane_signal[g.signal_lanes[:, 1]] = g.signal_lanes[:, 0]
    length = world.table.length
    counts = np.zeros(5, dtype=np.int64)
    waited = 0
    for _ in range(steps):
        f = world.traffic.fleet
        ids, lane0, lane1 = f.ids.copy(), f.path[:, 0].copy(), f.path[:, 1].copy()
        front0 = f.s + f.extent[:, 0]
        snap = world.step(None)
        f = world.traffic.fleet
        stayed = f.active & (f.ids == ids) & ((f.path[:, 0] == lane0) | (f.path[:, 0] == lane1))
        front1 = f.s + f.extent[:, 0] + np.where(f.path[:, 0] == lane1, length[lane0], 0.0)
        ahead = stayed & (lane_signal[lane1] >= 0)
        crossed = ahead & (front0 < length[lane0]) & (front1 >= length[lane0])
        np.add.at(counts, snap.signals[lane_signal[lane1[crossed]]], 1)
        standing = ahead & (length[lane0] - front1 < 2.0) & (f.speed < 0.05)
        waited += bool((snap.signals[lane_signal[lane1[standing]]] == RED).any())
    return counts, waited


@pytest.mark.parametrize("name", ["Town02", "grid_small"])
def test_background_traffic_runs_no_red_light(name: str):
    world = SimWorld(graph_of(name), seed=5, traffic_lights=True)
    world.set_traffic(20)
    counts, waited = entries_by_light_state(world, 3000)
    assert counts[RED] == 0 and world.stats["red_light_runs"] == 0
    assert counts[GREEN] > 20 and waited > 100, "vehicles should cross on green and wait at red"
    assert world.stats["background_collisions"] == 0 and world.stats["stuck_removals"] == 0


def trace(world: SimWorld, steps: int) -> tuple[np.ndarray, np.ndarray]:
    xy, signals = [], []
    for _ in range(steps):
        snap = world.step(None)
        xy.append(snap.actor_xy.copy())
        signals.append(snap.signals)
    return np.array(xy), np.array(signals)


def test_lights_are_deterministic_per_seed():
    runs = []
    for seed in (7, 7, 8):
        world = SimWorld(graph_of("Town02"), seed=seed, traffic_lights=True)
        world.set_traffic(20)
        runs.append(trace(world, 600))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][1], runs[2][1])
    # reset(seed) brings the same lights back.
    world = SimWorld(graph_of("Town02"), seed=7, traffic_lights=True)
    world.set_traffic(20)
    world.reset(7)
    assert np.array_equal(trace(world, 600)[1], runs[0][1])


def test_lights_off_every_light_is_green_and_nobody_waits_for_one():
    world = SimWorld(graph_of("Town02"), seed=0)
    assert world.lights is None and world.traffic.stop_lines is None
    world.set_traffic(20)
    _, signals = trace(world, 30)
    assert signals.shape == (30, 24) and np.all(signals == GREEN)


def bench_args(*argv: str):
    import argparse

    from vlmrl.bench import sim as bench_sim

    parser = argparse.ArgumentParser()
    bench_sim.add_arguments(parser)
    return bench_sim, parser.parse_args(list(argv))


def test_bench_sim_times_lights_beside_the_plain_world_and_reports_runs():
    from vlmrl.core.errors import UserError

    bench_sim, args = bench_args(
        "--map", str(shared_map_path("Town02")), "--traffic-lights", "--steps", "600", "--env-steps", "20"
    )
    result = bench_sim.run(args)
    assert result["traffic_lights"] is True and result["pedestrians"] == 0
    assert result["world_steps_per_second"] > 0 and result["baseline_world_steps_per_second"] > 0
    assert result["red_light_runs"] == 0 and result["gridlocks_over_60_s"] == 0
    bench_sim, args = bench_args("--pedestrians", "-1")
    with pytest.raises(UserError, match="--pedestrians must be >= 0"):
        bench_sim.run(args)
