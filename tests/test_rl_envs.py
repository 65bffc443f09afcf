"""Training envs built from a config: the settings that only training episodes use."""

from __future__ import annotations

from vlmrl.config import load_config
from vlmrl.core.state import Termination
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


def test_the_default_stall_time_is_the_papers_90_s():
    env = build_env(load_config(None, ["env.traffic=empty"]), seed=0, with_frames=False)
    assert env.unwrapped.stall_steps == 1350
    env.close()
