"""Collection in a worker process (`train.collect_in_worker`): the worker's envs step as the same envs in
this process do, a round is collected with the actor's weights from when it started (not the ones trained
after), random actions come before `learning_starts` only, errors arrive with their kind, and the training
clock counts the worker's CPU time (its memory is reported too)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from vlmrl.config import load_config
from vlmrl.rl.algorithms import build_model
from vlmrl.rl.collector import WorkerVecEnv
from vlmrl.rl.envs import EnvFactory
from vlmrl.rl.training import TrainingClock

CONFIG = [
    "algo.sac.use_sde=false",
    "algo.sac.buffer_size=2000",
    "algo.sac.batch_size=16",
    "train.labeller_queue=64",
]


@pytest.fixture(scope="module")
def config():
    return load_config("chen_sac", CONFIG)


@pytest.fixture
def worker(config):
    env = WorkerVecEnv([EnvFactory(config, config.seed, False, in_subprocess=True)], config.seed)
    yield env
    env.close()


@pytest.mark.parametrize("n_envs", [1, 2])
def test_worker_envs_step_as_the_same_envs_here_and_forward_vec_env_calls(config, n_envs):
    def factories(in_subprocess: bool) -> list[EnvFactory]:
        return [EnvFactory(config, config.seed + rank, False, in_subprocess, rank) for rank in range(n_envs)]

    here = DummyVecEnv(factories(in_subprocess=False))
    worker = WorkerVecEnv(factories(in_subprocess=True), config.seed)
    assert worker.num_envs == n_envs
    for env in (here, worker):
        env.seed(7)
    obs_here, obs_worker = here.reset(), worker.reset()
    assert obs_worker.keys() == obs_here.keys()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, n_envs, 2)).astype(np.float32)
    for action in actions:
        for key in obs_here:
            np.testing.assert_array_equal(obs_worker[key], obs_here[key])
        obs_here, rewards_here, dones_here, _ = here.step(action)
        obs_worker, rewards_worker, dones_worker, _ = worker.step(action)
        np.testing.assert_array_equal(rewards_worker, rewards_here)
        np.testing.assert_array_equal(dones_worker, dones_here)
    here.close()
    assert worker.get_attr("with_frames") == [False] * n_envs
    assert worker.worker_cpu_s() > 0.0
    assert 50.0 < worker.worker_peak_rss_mb() < 8000.0  # torch and the envs, in MB
    with pytest.raises(AttributeError, match="in the collection worker"):
        worker.env_method("no_such_method")
    assert worker.get_attr("with_frames") == [False] * n_envs  # an error leaves the worker serving
    worker.close()


def test_a_round_acts_with_the_weights_it_started_with(config, worker):
    model = build_model(config, worker, "cpu")
    assert model.env is worker  # not wrapped: LabelledSAC.collect_rollouts sees the worker
    actor = model.policy.actor
    with th.no_grad():  # a near-zero std: the sampled action is the mean action, to compare with
        actor.log_std.weight.zero_()
        actor.log_std.bias.fill_(-20.0)
    started_with = copy.deepcopy(model.policy)
    obs = worker.reset()
    worker.start_round(model, steps=12, first_step=10_000, random_before=0)
    with th.no_grad():  # trained while the round is collected: the round must not see it
        actor.mu.bias.add_(0.7)
    assert worker.round_in_flight
    steps = worker.finish_round()
    assert len(steps) == 12 and not worker.round_in_flight
    for buffer_actions, new_obs, _, dones, infos in steps:
        expected, _ = started_with.predict(obs, deterministic=True)
        now, _ = model.policy.predict(obs, deterministic=True)
        np.testing.assert_allclose(buffer_actions, started_with.scale_action(expected), atol=1e-4)
        assert np.abs(buffer_actions - model.policy.scale_action(now)).max() > 1e-2
        assert not dones.any() and "terminal_observation" not in infos[0]  # one episode: obs chain on
        obs = new_obs

    worker.start_round(model, steps=6, first_step=0, random_before=3)
    steps = worker.finish_round()
    random_part = np.concatenate([step[0] for step in steps[:3]])
    policy_part = np.concatenate([step[0] for step in steps[3:]])
    assert np.all(np.abs(random_part) <= 1.0)
    assert np.abs(random_part - random_part.mean(axis=0)).max() > 0.1  # uniform, not the policy's
    expected, _ = model.policy.predict(steps[2][1], deterministic=True)
    np.testing.assert_allclose(policy_part[0], model.policy.scale_action(expected)[0], atol=1e-4)


def test_the_training_clock_counts_the_worker_cpu_time():
    worker_s = [0.0]
    clock = TrainingClock(cpu_minutes=2.0, worker_cpu_s=lambda: worker_s[0])
    before = clock.cpu_minutes()
    worker_s[0] = 30.0
    assert clock.cpu_minutes() - before == pytest.approx(0.5, abs=0.01)
    assert clock.cpu_minutes() >= 2.5
