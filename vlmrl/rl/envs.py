"""Training environments: the DrivingEnv with what the labeller needs, vectorised for SB3.

`LabellingInputs` zeroes the env's reward (the labeller supplies the real one) and, for methods that
need a VLM, adds the step's RGB frame to `info` so that it reaches the labeller from any process.
More than one env runs in subprocesses (SB3's SubprocVecEnv), or all in one collection worker
(`vlmrl.rl.collector`); those ignore SIGINT and SIGTERM (a Ctrl-C
or a scheduler's stop reaches the whole process group), which the training process handles: it steps them
to its checkpoint, then shuts them down. Both report the CPU time of their processes (`worker_cpu_s`),
which `time.process_time` in the training process does not see, so that CPU budgets count it.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import SubprocVecEnv

from vlmrl.config import ExperimentConfig
from vlmrl.rl.buffers import FRAME_INFO_KEY

CPU_INFO_KEY = "process_cpu_s"  # the env process's CPU seconds so far, added to each step's info


class LabellingInputs(gym.Wrapper):
    """Reward 0 (a placeholder until labelled) and, with `with_frames`, `info["vlm_frame"]` every step."""

    def __init__(self, env: gym.Env, with_frames: bool) -> None:
        super().__init__(env)
        self.with_frames = with_frames

    def step(self, action: Any):
        """Step the env; its reward is dropped (the labeller writes it) and the VLM frame added to info."""
        obs, _, terminated, truncated, info = self.env.step(action)
        if self.with_frames:
            info[FRAME_INFO_KEY] = self.env.unwrapped.vlm_frame()
        return obs, 0.0, terminated, truncated, info


class ActionRepeat(gym.Wrapper):
    """Each action held for `repeat` world steps (fewer where the episode ends): one transition per decision,
    its observation, info and reward those of its last world step, which is the state the labeller rewards."""

    def __init__(self, env: gym.Env, repeat: int) -> None:
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any):
        """Step the env up to `repeat` times with `action`; what the last step returned."""
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                break
        return obs, reward, terminated, truncated, info


class ReportsProcessCpu(gym.Wrapper):
    """Adds the CPU seconds this process has used to every step's info (`CPU_INFO_KEY`), for an env that runs
    in a subprocess whose CPU the training process cannot see."""

    def step(self, action: Any):
        """Step the env and note this process's CPU time in the info."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        info[CPU_INFO_KEY] = time.process_time()
        return obs, reward, terminated, truncated, info

    def process_cpu_s(self) -> float:
        """The CPU seconds this process has used so far."""
        return time.process_time()


class CpuCountedSubprocVecEnv(SubprocVecEnv):
    """SB3's SubprocVecEnv over `ReportsProcessCpu` envs, counting their processes' CPU time from each step's
    infos (the key is taken out of them); `worker_cpu_s()` is their CPU time since they were built."""

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]]) -> None:
        super().__init__(list(env_fns))
        self._ready_s = np.array(self.env_method("process_cpu_s"), np.float64)
        self._latest_s = self._ready_s.copy()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = super().step_wait()
        for index, info in enumerate(infos):
            self._latest_s[index] = info.pop(CPU_INFO_KEY)
        return obs, rewards, dones, infos

    def worker_cpu_s(self) -> float:
        """CPU seconds the env processes have used since their envs were built, as of their last step."""
        return float(np.sum(self._latest_s - self._ready_s))


def build_env(config: ExperimentConfig, seed: int, with_frames: bool, rank: int = 0) -> gym.Env:
    """One training env for the config's world, map and traffic (a ScenarioEnv running env.training_scenario
    in its share of the episodes, if one is named); on CARLA, env `rank` uses its own server port
    (`carla.port + rank * carla.port_stride`, or `carla.ports[rank]`) and Traffic Manager port."""
    env_config = config.env
    common = dict(
        traffic=env_config.traffic,
        traffic_lights=env_config.traffic_lights,
        pedestrians=env_config.pedestrians,
        stall_time_s=env_config.stall_time_s,
        stall_truncates=env_config.stall_truncates,
        bev_coverage=env_config.bev_coverage,
        seed=seed,
    )
    env: gym.Env
    if env_config.training_scenario is not None:
        from vlmrl.scenarios.registry import make_scenario_env

        env = make_scenario_env(
            env_config.training_scenario,
            env_config.map,
            share=env_config.training_scenario_share,
            eval_mode=False,
            **common,
        )
    else:
        world_kwargs = {"carla": config.carla, "rank": rank} if env_config.world == "carla" else None
        env = gym.make(
            "vlmrl/Driving-v0",
            map=env_config.map,
            world=env_config.world,
            world_kwargs=world_kwargs,
            disable_env_checker=True,
            **common,
        )
    if config.algo.action_repeat > 1:
        env = ActionRepeat(env, config.algo.action_repeat)
    return LabellingInputs(env, with_frames)


class EnvFactory:
    """A picklable env constructor for one vec-env slot (SubprocVecEnv sends it to the worker)."""

    def __init__(
        self,
        config: ExperimentConfig,
        seed: int,
        with_frames: bool,
        in_subprocess: bool,
        rank: int = 0,
        report_cpu: bool = False,
    ) -> None:
        """`report_cpu` wraps the env in `ReportsProcessCpu` (for `CpuCountedSubprocVecEnv`)."""
        self.config = config
        self.seed = seed
        self.rank = rank
        self.with_frames = with_frames
        self.in_subprocess = in_subprocess
        self.report_cpu = report_cpu

    def __call__(self) -> gym.Env:
        if self.in_subprocess:
            for signum in (signal.SIGINT, signal.SIGTERM):
                signal.signal(signum, signal.SIG_IGN)
            import cv2

            cv2.setNumThreads(1)
        env = build_env(self.config, self.seed, self.with_frames, self.rank)
        return ReportsProcessCpu(env) if self.report_cpu else env


def make_vec_env(config: ExperimentConfig, n_envs: int, with_frames: bool):
    """n_envs envs seeded seed, seed+1, ...: all in one collection worker with `train.collect_in_worker`,
    else in this process for one and in subprocesses for more."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    in_worker = config.train.collect_in_worker
    subprocess = n_envs > 1 or in_worker
    report_cpu = subprocess and not in_worker  # a collection worker reports its CPU itself
    factories: list[Callable[[], gym.Env]] = [
        EnvFactory(config, config.seed + rank, with_frames, subprocess, rank, report_cpu)
        for rank in range(n_envs)
    ]
    if in_worker:
        from vlmrl.rl.collector import WorkerVecEnv

        return WorkerVecEnv(factories, config.seed)
    return CpuCountedSubprocVecEnv(factories) if subprocess else DummyVecEnv(factories)
