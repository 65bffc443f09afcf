"""env.traffic_lights on the ego's side: red-light infractions, obey's termination, the BEV's stop-line
channel, the autopilot at lights, the driving score's red-light penalty and the config's checks.

The light states are set by hand on a real SimWorld whose lights do not cycle (a real world in a chosen
state), except in the test of the autopilot among cycling lights.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_map_path

from vlmrl.config import load_config
from vlmrl.core.errors import UserError
from vlmrl.core.geometry import box_corners
from vlmrl.core.state import Termination
from vlmrl.core.world import SignalState
from vlmrl.envs.autopilot import Autopilot
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.maps import load_map, plan_route
from vlmrl.metrics import INFRACTION_PENALTIES, RouteEpisodeAccumulator, episode_driving_score
from vlmrl.render.bev import BEV_CHANNELS, BEV_SPEC, STOP_LINE_CHANNEL, BevRenderer
from vlmrl.render.geometry import apply_affine, world_to_view
from vlmrl.sim.world import SimWorld
from vlmrl.worlds import make_env

STRAIGHT = 3  # RoadOption.STRAIGHT, a connector's lane_option


@pytest.fixture(scope="module")
def town02():
    return load_map(shared_map_path("Town02"))


def straight_approach(graph) -> tuple[int, int, int, int]:
    """(signal, governed connector, start spawn, goal spawn) of a route that drives 15..45 m up to a
    light's stop line and straight through its junction."""
    successors = {lane: set(graph.successors[lane]) for lane in range(graph.n_lanes)}
    for signal, lane in graph.signal_lanes.tolist():
        if int(graph.lane_option[lane]) != STRAIGHT:
            continue
        before = [p for p in range(graph.n_lanes) if lane in successors[p]]
        for start in np.flatnonzero(np.isin(graph.spawn_lane, before)).tolist():
            left_m = graph.lane_length_m[graph.spawn_lane[start]] - graph.spawn_s[start]
            if not 15.0 <= left_m <= 45.0:
                continue
            for goal in range(len(graph.spawn_points)):
                if goal == start:
                    continue
                try:
                    plan = plan_route(graph, start, goal)
                except UserError:
                    continue
                if lane in plan.lanes.tolist() and plan.length_m < 150.0:
                    return signal, lane, start, goal
    raise AssertionError("Town02 has no straight signalised approach with spawn points")


def lights_env(graph, mode: str) -> tuple[DrivingEnv, SimWorld]:
    world = SimWorld(graph, seed=0)  # lights not cycling: the test sets their states
    return DrivingEnv(world, traffic="empty", traffic_lights=mode, eval_mode=True), world


def drive_through(env: DrivingEnv, steps: int, pedal: float = 0.6):
    """Follow the route's steering at a fixed pedal (blind to lights); the last step's outputs."""
    pilot = Autopilot()
    out = None
    for _ in range(steps):
        out = env.step(np.array([pilot(env)[0], pedal], dtype=np.float32))
        if out[2] or out[3]:
            break
    return out


def test_running_a_red_light_counts_once_per_light_per_episode(town02):
    signal, _, start, goal = straight_approach(town02)
    env, world = lights_env(town02, "observe")
    env.reset(seed=0, options={"route": (start, goal)})
    world.signal_states[:] = SignalState.RED
    counts = []
    for _ in range(150):
        _, _, terminated, truncated, info = env.step(np.array([Autopilot()(env)[0], 0.6], dtype=np.float32))
        counts.append(info["red_lights_run"])
        assert not terminated and not truncated
        if counts[-1] and counts.count(counts[-1]) > 30:
            break
    assert max(counts) == 1 and env.red_lights_run == [signal]
    x, y, yaw_deg = town02.spawn_points[start]  # back before the line, same episode: it is not counted again
    world.spawn_ego(float(x), float(y), float(yaw_deg))
    _, _, _, _, info = drive_through(env, 150)
    assert info["red_lights_run"] == 1 and env.red_lights_run == [signal]
    _, info = env.reset(seed=0, options={"route": (start, goal)})  # a new episode counts afresh
    assert info["red_lights_run"] == 0
    world.signal_states[:] = SignalState.RED
    _, _, _, _, info = drive_through(env, 150)
    assert info["red_lights_run"] == 1


@pytest.mark.parametrize("state", [SignalState.GREEN, SignalState.YELLOW])
def test_green_and_yellow_lights_are_no_infraction(town02, state):
    _, _, start, goal = straight_approach(town02)
    env, world = lights_env(town02, "obey")
    env.reset(seed=0, options={"route": (start, goal)})
    world.signal_states[:] = state
    _, _, terminated, _, info = drive_through(env, 400)
    assert info["red_lights_run"] == 0 and env.red_lights_run == []
    assert terminated and info["termination"] == "route_end"


def test_obey_ends_the_episode_on_a_red_light(town02):
    signal, _, start, goal = straight_approach(town02)
    env, world = lights_env(town02, "obey")
    env.reset(seed=0, options={"route": (start, goal)})
    world.signal_states[:] = SignalState.RED
    _, _, terminated, truncated, info = drive_through(env, 200)
    assert terminated and not truncated and info["termination"] == "red_light"
    assert int(info["state"].termination) == Termination.RED_LIGHT and env.red_lights_run == [signal]


def test_lights_off_keeps_the_default_observation_and_info(town02):
    env = DrivingEnv(SimWorld(town02, seed=0), traffic="empty")
    obs, info = env.reset(seed=0)
    assert obs["bev"].shape == (len(BEV_CHANNELS), BEV_SPEC.size_px, BEV_SPEC.size_px)
    assert "red_lights_run" not in info
    observing, _ = lights_env(town02, "observe")
    assert observing.observation_space["bev"].shape == (len(BEV_CHANNELS) + 1, 56, 56)


def test_stop_line_channel_draws_red_and_yellow_lines_across_the_governed_lane_start(town02):
    signal, lane, _, _ = straight_approach(town02)
    first = town02.lane_start[lane]
    line_xy, yaw = town02.points[first], float(town02.point_yaw[first])
    ego = line_xy - 8.0 * np.array([np.cos(yaw), np.sin(yaw)])  # 8 m before the line, facing it
    renderer = BevRenderer(town02, stop_lines=True)
    channel = renderer.channels.index(STOP_LINE_CHANNEL)
    expected_col, expected_row = apply_affine(world_to_view(BEV_SPEC, ego, yaw), line_xy)
    assert expected_row == pytest.approx(BEV_SPEC.ego_pixel[1] - 8.0 * BEV_SPEC.pixels_per_m)
    ego_box = box_corners(ego, yaw, np.array([2.4, 1.1]))[0]
    others = np.full(len(town02.signals), int(SignalState.GREEN))
    for state, value in ((SignalState.RED, 255), (SignalState.YELLOW, 120), (SignalState.GREEN, 0)):
        states = others.copy()
        states[signal] = state
        masks = renderer.render(ego, yaw, ego_box, np.zeros((0, 2)), [np.zeros((0, 4, 2))] * 4, states)
        lines = masks[channel]
        row, col = int(round(expected_row)), int(round(expected_col))
        assert lines[row, col] == value
        assert lines.max() == value  # nothing else drawn: every other light is green
        if value:
            rows, cols = np.nonzero(lines)
            assert abs(rows.mean() - expected_row) < 1.0  # a line across the lane, at its start
            assert cols.max() - cols.min() >= round(town02.point_width[first] * BEV_SPEC.pixels_per_m) - 1
    assert np.array_equal(
        masks[: len(BEV_CHANNELS)],
        BevRenderer(town02).render(ego, yaw, ego_box, np.zeros((0, 2)), [np.zeros((0, 4, 2))] * 4),
    )  # the default channels are unchanged by the extra one


def test_autopilot_stops_at_a_red_light_and_goes_on_green(town02):
    _, lane, start, goal = straight_approach(town02)
    line_xy = town02.points[town02.lane_start[lane]]
    env, world = lights_env(town02, "obey")
    env.reset(seed=0, options={"route": (start, goal)})
    world.signal_states[:] = SignalState.RED
    pilot = Autopilot()
    for _ in range(300):
        _, _, terminated, _, info = env.step(pilot(env))
        assert not terminated
    snap = env.snapshot
    heading = np.array([np.cos(snap.ego_yaw_rad), np.sin(snap.ego_yaw_rad)])
    front_to_line = float((line_xy - snap.ego_xy) @ heading) - float(snap.ego_extent[0])
    assert snap.ego_speed_ms < 0.1 and 0.0 < front_to_line < 6.0  # waiting just before the stop line
    world.signal_states[:] = SignalState.GREEN
    for _ in range(400):
        _, _, terminated, _, info = env.step(pilot(env))
        if terminated:
            break
    assert info["termination"] == "route_end" and info["red_lights_run"] == 0


def test_autopilot_among_cycling_lights_runs_no_red_light(town02):
    env = make_env(str(shared_map_path("Town02")), "empty", traffic_lights="obey", eval_mode=True, seed=0)
    pilot = Autopilot()
    stopped_at_red = 0
    for route_index in range(3):
        env.reset(seed=route_index, options={"route_index": route_index})
        for _ in range(1500):
            _, _, terminated, truncated, info = env.step(pilot(env))
            snap = env.snapshot
            stopped_at_red += snap.ego_speed_ms < 0.05 and (snap.signals == SignalState.RED).any()
            if terminated or truncated:
                break
        assert info["red_lights_run"] == 0 and info.get("termination") != "red_light"
    assert stopped_at_red > 0


def test_red_light_infraction_carries_the_leaderboard_penalty(town02):
    _, _, start, goal = straight_approach(town02)
    env, world = lights_env(town02, "observe")
    env.reset(seed=0, options={"route": (start, goal)})
    world.signal_states[:] = SignalState.RED
    record = RouteEpisodeAccumulator()
    for _ in range(400):
        _, _, terminated, _, info = env.step(np.array([Autopilot()(env)[0], 0.6], dtype=np.float32))
        record.step(info["state"], info["red_lights_run"])
        if terminated:
            break
    episode = record.finish(
        info["termination"],
        map="Town02",
        traffic="empty",
        seed=0,
        route_index=0,
        repeat=0,
        start=start,
        goal=goal,
        episode_seed=0,
        route_length_m=100.0,
    )
    assert episode.red_lights_run == 1 and episode.infractions.count("red_light") == 1
    assert episode_driving_score(episode) == pytest.approx(
        episode.route_completion * INFRACTION_PENALTIES["red_light"]
    )
    assert INFRACTION_PENALTIES["red_light"] == 0.70


def test_bad_light_modes_are_one_line_user_errors(town02, tmp_path):
    for override in ("env.traffic_lights=red", "env.traffic_lights=on", "env.pedestrians=-3"):
        with pytest.raises(UserError) as caught:
            load_config(None, [override])
        assert "\n" not in str(caught.value) and override.split("=")[0] in str(caught.value)
    assert load_config(None, ["env.traffic_lights=off"]).env.traffic_lights == "off"  # YAML's off is False
    assert load_config(None, ["env.traffic_lights=obey"]).env.traffic_lights == "obey"
    with pytest.raises(UserError, match="traffic_lights 'green'"):
        make_env("grid_small", traffic_lights="green")
    with pytest.raises(UserError, match="traffic_lights"):
        DrivingEnv(SimWorld(town02, seed=0), traffic_lights="always")
