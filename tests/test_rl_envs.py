"""Training envs built from a config: the settings that only training episodes use."""

from __future__ import annotations

import pytest

from vlmrl.config import load_config
from vlmrl.core.state import Termination
from vlmrl.rewards.factors import failed
from vlmrl.rl.envs import build_env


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
