"""Training envs built from a config: the settings that only training episodes use."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

from vlmrl.config import load_config
from vlmrl.core.errors import UserError
from vlmrl.core.state import Termination
from vlmrl.envs.autopilot import Autopilot
from vlmrl.rewards.factors import failed
from vlmrl.rl.envs import CPU_INFO_KEY, CpuCountedSubprocVecEnv, build_env, make_vec_env
from vlmrl.rl.training import TrainingClock


def test_a_training_env_stalls_after_the_configs_stall_time():
    config = load_config(None, ["env.traffic=empty", "env.stall_time_s=2"])
    env = build_env(config, seed=0, with_frames=False)
    env.reset(seed=0)
    steps = 1
    while not env.step([0.0, -1.0])[2]:
        steps += 1
    assert steps == 30  # 2 s x 15 steps/s below 1 km/h
    assert env.unwrapped.state.termination == Termination.STALLED
    env.close()


@pytest.mark.parametrize("truncates", [False, True])
def test_a_stall_fails_with_the_penalty_or_with_stall_truncates_is_cut_short_without_it(truncates):
    overrides = ["env.traffic=empty", "env.stall_time_s=1", f"env.stall_truncates={truncates}"]
    env = build_env(load_config(None, overrides), seed=0, with_frames=False)
    env.reset(seed=0)
    for _ in range(15):
        _, _, terminated, truncated, info = env.step([0.0, -1.0])
    assert info["termination"] == "stalled" and (terminated, truncated) == (not truncates, truncates)
    assert bool(failed(env.unwrapped.state)[0]) is not truncates  # the terminal penalty's condition
    env.close()


def test_the_default_stall_time_is_the_papers_90_s():
    env = build_env(load_config(None, ["env.traffic=empty"]), seed=0, with_frames=False)
    assert env.unwrapped.stall_steps == 1350
    env.close()


def test_action_repeat_holds_each_action_for_its_world_steps_and_stops_at_the_episodes_end():
    """algo.action_repeat 4: one training step is four world steps, the last decision of an episode only as
    many as the episode had left (a stall after 1 s = 15 steps: 4 + 4 + 4 + 3)."""
    config = load_config(None, ["env.traffic=empty", "env.stall_time_s=1", "algo.action_repeat=4"])
    env = build_env(config, seed=0, with_frames=False)
    env.reset(seed=0)
    world = env.unwrapped
    start = world.snapshot.frame
    frames = []
    terminated = False
    while not terminated:
        terminated = env.step([0.0, -1.0])[2]
        frames.append(world.snapshot.frame - start)
    assert frames == [4, 8, 12, 15]
    assert world.state.termination == Termination.STALLED
    env.close()


def scenario_config(*overrides: str):
    return load_config(None, ["env.traffic=empty", "env.training_scenario=queue_ahead", *overrides])


def test_a_share_of_training_episodes_run_the_training_scenario_with_its_standing_car_on_the_route():
    """env.training_scenario_share 0.5: about half the resets (seeded) place queue_ahead's standing car on
    the route's lane; the others are ordinary training episodes on a random route, with no car added."""
    env = build_env(scenario_config("env.training_scenario_share=0.5"), seed=0, with_frames=False)
    world = env.unwrapped
    scripted = []
    for episode in range(40):
        env.reset(seed=100 + episode)
        env.step([0.0, 0.0])
        snap = world.snapshot
        scripted.append(world.scripted)
        if world.scripted:
            assert not world.eval_mode and len(snap.actor_ids) == 1
            assert world.route_pair == (world.spot.start, world.spot.goal)
            assert float(snap.actor_speed_ms[0]) == 0.0  # it stands
        else:
            assert len(snap.actor_ids) == 0
    assert 10 <= sum(scripted) <= 30
    env.close()


def test_a_scripted_training_episode_goes_on_past_the_scenarios_route_as_training_episodes_do():
    """The scenario's route ends, and the training episode chains the next one (evaluation would end it);
    the script, which measures along the spot's route, is updated no more."""
    env = build_env(scenario_config("env.training_scenario_share=1.0"), seed=0, with_frames=False)
    world = env.unwrapped
    env.reset(seed=0)
    script_updated_on = []
    update = world._script.update
    world._script.update = lambda env: (script_updated_on.append(env.route_pair), update(env))
    pilot = Autopilot()
    first_route = world.route_pair
    for _ in range(3000):
        _, _, terminated, truncated, info = env.step(pilot(world))
        assert not (terminated or truncated), info
        if world.route_pair[0] is None:  # a route chained from where the ego is
            break
    assert first_route == (world.spot.start, world.spot.goal) and world.route_pair[0] is None
    for _ in range(20):
        env.step(pilot(world))
    assert script_updated_on and set(script_updated_on) == {first_route}
    assert world.scripted  # its outcome is still reported when the episode ends
    env.close()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env.training_scenario=queue_ahead"], "go together"),
        (["env.training_scenario_share=0.3"], "go together"),
        (["env.training_scenario=queue_ahead", "env.training_scenario_share=1.5"], "less than or equal to 1"),
        (
            ["env.world=carla", "env.training_scenario=queue_ahead", "env.training_scenario_share=0.3"],
            "embedded simulator only",
        ),
    ],
)
def test_a_training_scenario_needs_a_share_and_the_embedded_simulator(overrides, message):
    with pytest.raises(UserError, match=message):
        load_config(None, overrides)


def test_an_unknown_training_scenario_is_refused_before_the_run_starts(tmp_path):
    run_dir = tmp_path / "run"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "vlmrl",
            "train",
            "--steps",
            "10",
            "--run-dir",
            str(run_dir),
            "--no-progress",
            "--set",
            "env.training_scenario=no_such_preset",
            "--set",
            "env.training_scenario_share=0.2",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "unknown scenario 'no_such_preset'" in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not run_dir.exists()


def test_two_envs_in_subprocesses_report_their_cpu_time_to_the_training_clock():
    """time.process_time in the training process does not see its env subprocesses: they report theirs, so
    that train.budget_cpu_minutes counts it."""
    config = load_config("chen_sac", ["train.n_envs=2"])
    env = make_vec_env(config, 2, with_frames=False)
    try:
        assert isinstance(env, CpuCountedSubprocVecEnv)
        clock = TrainingClock(worker_cpu_s=env.worker_cpu_s)
        env.reset()
        before_s, own_before_s = env.worker_cpu_s(), time.process_time()
        for _ in range(150):
            _, _, _, infos = env.step(np.zeros((2, 2), np.float32))
            assert all(CPU_INFO_KEY not in info for info in infos)
        children_s = env.worker_cpu_s() - before_s
        own_s = time.process_time() - own_before_s
        assert children_s > 0.05  # 150 steps of two envs with traffic
        assert clock.cpu_minutes() * 60.0 >= children_s + own_s - 0.01
    finally:
        env.close()
