"""DrivingEnv on the embedded simulator: spaces, checkers, actions, determinism, routes and termination."""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np
import pytest
from conftest import shared_map_path

import vlmrl  # noqa: F401  (registers vlmrl/Driving-v0)
from vlmrl.core.errors import UserError
from vlmrl.core.state import CollisionKind, DrivingState, Termination
from vlmrl.envs.autopilot import Autopilot
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.envs.eval_routes import MIN_JUNCTIONS, eval_routes, junctions_crossed
from vlmrl.maps import load_map, plan_route
from vlmrl.worlds import make_env


@pytest.fixture(scope="module")
def town02() -> str:
    return str(shared_map_path("Town02"))


@pytest.fixture(scope="module")
def graph(town02):
    return load_map(town02)


def short_route(graph, lo: float = 50.0, hi: float = 120.0) -> tuple[int, int]:
    """A spawn-point pair whose route is lo..hi metres long (deterministic scan)."""
    n = len(graph.spawn_points)
    for start in range(n):
        for goal in range(n):
            if goal != start:
                try:
                    if lo <= plan_route(graph, start, goal).length_m <= hi:
                        return start, goal
                except UserError:
                    continue
    raise AssertionError("no short route found")


def straight_start(graph, clear_m: float = 30.0) -> tuple[int, int]:
    """(start, goal) where the start's lane runs straight ahead for clear_m metres."""
    for start in range(len(graph.spawn_points)):
        lane, s = int(graph.spawn_lane[start]), float(graph.spawn_s[start])
        if graph.lane_length_m[lane] - s < clear_m + 5:
            continue
        a, b = graph.lane_start[lane], graph.lane_start[lane + 1]
        ahead = (graph.point_s[a:b] >= s) & (graph.point_s[a:b] <= s + clear_m)
        yaw = np.unwrap(graph.point_yaw[a:b][ahead])
        if np.ptp(yaw) < 0.02:
            return start, (start + 1) % len(graph.spawn_points)
    raise AssertionError("no straight start found")


def drive(env, action, max_steps: int = 3000):
    """Repeat one action until the episode ends; returns the last step's (terminated, truncated, info)."""
    for _ in range(max_steps):
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return terminated, truncated, info
    raise AssertionError(f"episode did not end in {max_steps} steps")


def test_observations_match_the_space(town02):
    env = make_env(town02, "regular", seed=1, reward_fn=lambda state: float(state.speed_kmh) - 1.0)
    obs, info = env.reset()
    assert obs["bev"].shape == (8, 56, 56) and obs["bev"].dtype == np.uint8
    assert obs["state"].shape == (3,) and obs["state"].dtype == np.float32
    assert obs["waypoints"].shape == (15, 2) and obs["waypoints"].dtype == np.float32
    rng = np.random.default_rng(0)
    for _ in range(60):
        assert env.observation_space.contains(obs)
        assert isinstance(info["state"], DrivingState)
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-0.3, 1.0, 2) * [0.2, 1.0])
        assert reward == float(info["state"].speed_kmh) - 1.0  # the env's reward is reward_fn(state)
        if terminated or truncated:
            obs, info = env.reset()
    assert obs["bev"][7].max() == 255 and obs["bev"][0].max() == 255
    obs, _ = env.reset()  # a fresh route (>= 30 m): the 15 waypoints are ahead, about 1 m apart, in order
    waypoints = obs["waypoints"]
    assert waypoints[0, 0] > -1.0
    np.testing.assert_allclose(np.linalg.norm(np.diff(waypoints, axis=0), axis=1), 1.0, atol=0.15)


def test_gymnasium_and_sb3_checkers_pass(town02):
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gymnasium.make(
        "vlmrl/Driving-v0", map=town02, traffic="regular", seed=0, render_mode="rgb_array"
    ).unwrapped
    gym_check(env)
    with pytest.warns(UserWarning, match="waypoints"):  # SB3 only remarks that (15, 2) is not flat
        sb3_check(env)


def test_registered_with_gymnasium(town02):
    env = gymnasium.make("vlmrl/Driving-v0", map=town02, traffic="empty", eval_mode=True, seed=3)
    assert isinstance(env.unwrapped, DrivingEnv) and env.unwrapped.eval_mode
    obs, _ = env.reset()
    assert env.observation_space.contains(obs)
    assert env.unwrapped.vlm_frame().shape == (224, 224, 3)


def test_actions_are_clipped_and_nan_is_rejected_before_anything_moves(town02):
    env = make_env(town02, "empty", seed=0)
    env.reset()
    env.step([5.0, 9.0])
    control = env.snapshot.ego_control
    assert control.throttle == 1.0 and control.brake == 0.0
    assert control.steer == pytest.approx(0.25)  # smoothed from 0 toward the clipped +1 (factor 0.75)
    env.step(np.array([-3.0, -2.0], dtype=np.float32))
    control = env.snapshot.ego_control
    assert control.throttle == 0.0 and control.brake == 1.0
    frame, state = env.snapshot.frame, env.state
    for bad in ([np.nan, 0.0], [0.0, np.inf], [0.1]):
        with pytest.raises(ValueError):
            env.step(bad)
    assert env.snapshot.frame == frame and env.state is state


def test_same_seed_same_episode_and_another_seed_differs(town02):
    def rollout(seed: int):
        env = make_env(town02, "regular", seed=seed)
        obs, _ = env.reset()
        actions = np.random.default_rng(7).uniform([-0.2, 0.0], [0.2, 0.8], (40, 2))
        frames = [obs["bev"]]
        for action in actions:
            obs, *_ = env.step(action)
            frames.append(obs["bev"])
        return env.route_pair, np.stack(frames), env.snapshot.actor_xy.copy(), obs

    pair_a, bev_a, actors_a, obs_a = rollout(5)
    pair_b, bev_b, actors_b, obs_b = rollout(5)
    assert pair_a == pair_b and np.array_equal(bev_a, bev_b) and np.array_equal(actors_a, actors_b)
    assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
    pair_c, _, actors_c, _ = rollout(6)
    assert not np.array_equal(actors_c, actors_a)


def test_reset_twice_with_one_seed_gives_the_same_traffic(town02):
    env = make_env(town02, "regular", seed=0)
    first, _ = env.reset(seed=11)
    second, _ = env.reset(seed=11)
    assert np.array_equal(first["bev"], second["bev"])


def test_routes_chain_without_teleport_until_3000_m(town02):
    env = make_env(town02, "empty", seed=2)
    autopilot = Autopilot()
    env.reset()
    plans, max_step, starts_near_ego = [env.route], 0.0, []
    for _ in range(20000):
        _, _, terminated, truncated, info = env.step(autopilot(env))
        max_step = max(max_step, float(info["state"].distance_step_m))
        if env.route is not plans[-1]:
            plans.append(env.route)
            starts_near_ego.append(float(np.linalg.norm(env.route.waypoints[0] - env.snapshot.ego_xy)))
        if terminated or truncated:
            break
    state = info["state"]
    assert truncated and not terminated and info["termination"] == "distance"
    assert int(state.termination) == Termination.DISTANCE and not bool(state.terminal)
    assert 3000.0 <= float(state.distance_driven_m) < 3002.0
    assert max_step < 1.0  # only driven metres count: no jump anywhere
    assert len(plans) >= 4 and max(starts_near_ego) < 3.0  # each new route starts where the ego is
    assert float(state.routes_completed) == pytest.approx(len(plans) - 1 + float(state.route_progress))


def test_collision_with_a_stopped_vehicle_terminates(town02, graph):
    env = make_env(town02, "empty", seed=0)
    start, goal = straight_start(graph)
    env.reset(options={"route": (start, goal)})
    lane, s = int(graph.spawn_lane[start]), float(graph.spawn_s[start])
    env.world.add_vehicle([lane], s + 25.0, speed_ms=0.0, desired_speed_ms=0.0)
    terminated, _, info = drive(env, [0.0, 1.0])
    state = info["state"]
    assert terminated and info["termination"] == "collision" and bool(state.terminal)
    assert int(state.collision_kind) == CollisionKind.VEHICLE and bool(state.collided)
    assert float(state.collision_speed_kmh) > 10.0 and not bool(state.success)


def test_leaving_the_road_is_a_static_collision_in_eval(town02, graph):
    env = make_env(town02, "empty", seed=0, eval_mode=True)
    env.reset(options={"route": straight_start(graph)})
    terminated, _, info = drive(env, [1.0, 0.6])  # hard right: over the kerb (no off-route check in eval)
    assert terminated and int(info["state"].collision_kind) == CollisionKind.STATIC


def test_drifting_into_the_oncoming_lane_is_off_route_in_training(town02, graph):
    env = make_env(town02, "empty", seed=0)
    env.reset(options={"route": straight_start(graph)})
    terminated, _, info = drive(env, [-0.3, 0.5])
    assert terminated and info["termination"] == "off_route"
    assert float(info["state"].lateral_offset_m) < -3.0


def test_standing_still_for_90_s_stalls(town02):
    env = make_env(town02, "empty", seed=0)
    env.reset()
    endings = [env.step([0.0, -1.0])[2] for _ in range(1350)]
    assert endings.index(True) == 1349  # 90 s x 15 steps/s below 1 km/h
    assert env.state.termination == Termination.STALLED


def test_optional_speed_limit_terminates_in_training(town02, graph):
    env = make_env(town02, "empty", seed=0, max_speed_kmh=15.0)
    env.reset(options={"route": straight_start(graph)})
    terminated, _, info = drive(env, [0.0, 1.0])
    assert terminated and info["termination"] == "too_fast" and float(info["state"].speed_kmh) > 15.0


def test_eval_episode_ends_at_the_route_end_with_success(town02, graph):
    env = make_env(town02, "empty", seed=0, eval_mode=True)
    autopilot = Autopilot()
    env.reset(options={"route": short_route(graph)})
    for _ in range(3000):
        _, _, terminated, truncated, info = env.step(autopilot(env))
        if terminated or truncated:
            break
    state = info["state"]
    assert terminated and info["termination"] == "route_end" and info["is_success"]
    assert bool(state.success) and float(state.route_progress) > 0.99
    assert np.linalg.norm(env.snapshot.ego_xy - env.route.waypoints[-1]) <= 5.0


def test_driving_state_has_every_field_as_a_0d_array(town02):
    env = make_env(town02, "regular", seed=4)
    env.reset()
    for _ in range(30):
        _, _, _, _, info = env.step([0.05, 0.6])
    state = info["state"]
    for field in dataclasses.fields(DrivingState):
        value = getattr(state, field.name)
        assert isinstance(value, np.ndarray) and value.shape == (), field.name
    assert 0.0 < float(state.speed_kmh) < 60.0 and float(state.distance_driven_m) > 0.0
    assert float(state.longitudinal_speed_ms) > 0.0 and 0.0 <= float(state.front_distance_m) <= 20.0
    assert float(state.steer) > 0.0 and float(state.steer_std_episode) > 0.0
    assert len(DrivingState.stack([state, state])) == 2


def test_eval_routes_are_ten_fixed_routes_across_junctions(town02, graph):
    routes = eval_routes(graph)
    assert len(routes) == 10 and len({start for start, _ in routes}) == 10
    for start, goal in routes:
        assert junctions_crossed(graph, plan_route(graph, start, goal).lanes) >= MIN_JUNCTIONS
    env = make_env(town02, "empty", eval_mode=True, seed=0)
    pairs = []
    for _ in range(11):
        env.reset()
        pairs.append(env.route_pair)
    assert pairs[:10] == routes and pairs[10] == routes[0]  # in order from the first, then around again


def test_bad_input_is_a_user_error(town02):
    with pytest.raises(UserError, match="unknown map"):
        make_env("no_such_town")
    with pytest.raises(UserError, match="traffic"):
        make_env(town02, "heavy")
    env = make_env(town02, "empty")
    with pytest.raises(UserError, match="out of range"):
        env.reset(options={"route": (0, 100000)})
    with pytest.raises(UserError, match="render_mode"):
        make_env(town02, "empty", render_mode="human")


def test_lateral_offset_std_matches_numpy_over_the_last_30_offsets(town02):
    from vlmrl.envs.driving_env import population_std

    values = list(np.random.default_rng(1).normal(0.0, 0.7, 30))
    assert population_std(values) == pytest.approx(float(np.std(values)))
    env = make_env(town02, "empty", seed=0)
    env.reset()
    offsets = []
    for step in range(60):
        _, _, _, _, info = env.step([0.15 * np.sin(step / 5.0), 0.5])
        offsets.append(float(info["state"].lateral_offset_m))
    assert float(info["state"].lateral_offset_std_m) == pytest.approx(float(np.std(offsets[-30:])), abs=1e-9)
