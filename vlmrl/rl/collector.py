"""SAC's collection in a worker process: the envs and a copy of the actor there, the update here.

SB3's SAC collects `train_freq` env steps, then trains, on one thread, so on two cores the second one
mostly idles (a run's time: the update ~65 %, collection ~16 %, the labeller thread the rest; docs/results).
With `train.collect_in_worker` the envs, the VLM frames they render and a copy of the actor run in a
worker process. While the learner trains on round k, the worker collects round k+1 with the actor's
weights from before that training: one round stale, as in actor-learner designs (Ape-X, Horgan et al.,
2018). The learner then stores each step of a round exactly as SB3's loop does (same callback, replay
buffer and labeller); only where the actions are computed, and with which weights, differs.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import pickle
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import RolloutReturn
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from vlmrl.rl.monitor import peak_rss_mb

if TYPE_CHECKING:
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.sac import SAC

CLOSE_TIMEOUT_S = 30.0  # a round in flight (64 env steps) ends well within this

# One collected step as SB3's loop sees it: (buffer actions, new obs, rewards, dones, infos).
Step = tuple[np.ndarray, Any, np.ndarray, np.ndarray, list[dict[str, Any]]]


def _serve(conn: Connection, factories: Sequence[Callable[[], gym.Env]], seed: int) -> None:
    """The worker's loop: build the envs, then answer (command, payload) requests until "close"."""
    for signum in (signal.SIGINT, signal.SIGTERM):  # the trainer stops its workers itself
        signal.signal(signum, signal.SIG_IGN)
    th.set_num_threads(1)
    th.manual_seed(seed)
    try:
        venv = DummyVecEnv(list(factories))
    except Exception as exc:
        _send_error(conn, exc)
        return
    venv.action_space.seed(seed)
    policy: Any = None
    obs: Any = None
    conn.send(("ok", (venv.num_envs, venv.observation_space, venv.action_space, time.process_time())))
    while True:
        command, payload = conn.recv()
        try:
            if command == "close":
                venv.close()
                conn.send(("ok", None))
                return
            if command == "policy":
                policy = _from_torch_bytes(payload)
                policy.set_training_mode(False)
                result: Any = None
            elif command == "reset":
                seeds, options = payload
                if seeds[0] is not None:
                    venv.seed(seeds[0])
                venv.set_options(options)
                obs = result = venv.reset()
            elif command == "step":
                result = venv.step(payload)
                obs = result[0]
            elif command == "round":
                result, obs = _collect(venv, policy, obs, **payload)
            else:  # "call": a VecEnv method by name (get_attr, env_method, ...)
                name, args, kwargs = payload
                result = getattr(venv, name)(*args, **kwargs)
        except Exception as exc:
            _send_error(conn, exc)
            continue
        conn.send(("ok", (result, time.process_time(), peak_rss_mb())))


def _collect(
    venv: VecEnv,
    policy: Any,
    obs: Any,
    *,
    actor_state: bytes,
    steps: int,
    first_step: int,
    random_before: int,
    sde_sample_freq: int,
) -> tuple[list[Step], Any]:
    """`steps` env steps from `obs` with SB3's action sampling (uniform before step `random_before`,
    else the actor's stochastic action, gSDE noise resampled as SB3 does); the steps and the last obs."""
    policy.actor.load_state_dict(_from_torch_bytes(actor_state))
    n_envs = venv.num_envs
    if policy.actor.use_sde:
        policy.actor.reset_noise(n_envs)
    collected: list[Step] = []
    for index in range(steps):
        if policy.actor.use_sde and sde_sample_freq > 0 and index % sde_sample_freq == 0:
            policy.actor.reset_noise(n_envs)
        if first_step + index * n_envs < random_before:
            unscaled = np.array([venv.action_space.sample() for _ in range(n_envs)])
        else:
            unscaled, _ = policy.predict(obs, deterministic=False)
        buffer_actions = policy.scale_action(unscaled)
        obs, rewards, dones, infos = venv.step(policy.unscale_action(buffer_actions))
        collected.append((buffer_actions, obs, rewards, dones, infos))
    return collected, obs


def _torch_bytes(value: Any) -> bytes:
    """`value` saved by torch into bytes: tensors travel as plain bytes (a multiprocessing pipe would move
    each through its own shared-memory file and a file-descriptor handover)."""
    blob = io.BytesIO()
    th.save(value, blob)
    return blob.getvalue()


def _from_torch_bytes(blob: bytes) -> Any:
    """What `_torch_bytes` saved (our own policy object, so not weights_only), on the CPU: the worker acts
    there whatever the learner's device, so it never opens a second CUDA context."""
    return th.load(io.BytesIO(blob), map_location="cpu", weights_only=False)


def _send_error(conn: Connection, exc: Exception) -> None:
    """Send the worker's exception, with its traceback as a note: the exception itself where it survives
    pickling (so the trainer can tell its kind, such as WorldConnectionLost), else its text."""
    exc.add_note(f"in the collection worker:\n{traceback.format_exc()}")
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        exc = RuntimeError(f"{type(exc).__name__}: {exc}\n" + "\n".join(exc.__notes__))
    conn.send(("error", exc))


class WorkerVecEnv(VecEnv):
    """The envs of `factories` in a worker process, stepped in rounds by `start_round`/`finish_round` (and,
    as any VecEnv, one step at a time); `worker_cpu_s()` is the worker's CPU time since it was ready and
    `worker_peak_rss_mb()` its peak memory (a forkserver's child is not this process's child to getrusage)."""

    def __init__(self, factories: Sequence[Callable[[], gym.Env]], seed: int) -> None:
        methods = mp.get_all_start_methods()
        context = mp.get_context("forkserver" if "forkserver" in methods else "spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, list(factories), seed), daemon=True)
        self._process.start()
        child.close()
        self._in_flight = False
        self._policy_sent = False
        self._closed = False
        self._worker_cpu_s = 0.0
        self._worker_peak_rss_mb = 0.0
        n_envs, observation_space, action_space, self._cpu_ready_s = self._receive()
        super().__init__(n_envs, observation_space, action_space)

    def worker_cpu_s(self) -> float:
        """CPU seconds the worker has used since its envs were built, as of its last answer."""
        return self._worker_cpu_s

    def worker_peak_rss_mb(self) -> float:
        """The worker's peak resident memory in MB, as of its last answer."""
        return self._worker_peak_rss_mb

    @property
    def round_in_flight(self) -> bool:
        """Whether the worker is collecting a round that `finish_round` has not taken yet."""
        return self._in_flight

    def start_round(self, model: SAC, steps: int, first_step: int, random_before: int) -> None:
        """Have the worker collect `steps` steps per env with the model's actor as it is now, the first of
        them at step `first_step` (uniform random actions before step `random_before`)."""
        assert not self._in_flight, "a round is already in flight"
        if not self._policy_sent:
            self._request("policy", _torch_bytes(model.policy))
            self._policy_sent = True
        order = {
            "actor_state": _torch_bytes(model.policy.actor.state_dict()),
            "steps": steps,
            "first_step": first_step,
            "random_before": random_before,
            "sde_sample_freq": model.sde_sample_freq,
        }
        self._conn.send(("round", order))
        self._in_flight = True

    def finish_round(self) -> list[Step]:
        """The steps of the round in flight, waiting for the worker to finish it."""
        assert self._in_flight, "no round in flight"
        self._in_flight = False
        return self._receive_result()

    def reset(self) -> Any:
        if self._in_flight:  # the round's steps belong to the episodes a reset ends
            self.finish_round()
        obs = self._request("reset", (self._seeds, self._options))
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> Any:
        return self._request("step", self._actions)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._in_flight and self._conn.poll(CLOSE_TIMEOUT_S):
                self._conn.recv()
            self._conn.send(("close", None))
            if self._conn.poll(CLOSE_TIMEOUT_S):
                self._conn.recv()
        except (BrokenPipeError, EOFError, ConnectionResetError):
            pass
        self._process.join(CLOSE_TIMEOUT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return self._request("call", ("get_attr", (attr_name, indices), {}))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        self._request("call", ("set_attr", (attr_name, value, indices), {}))

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        return self._request(
            "call", ("env_method", (method_name, *method_args), {"indices": indices, **method_kwargs})
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
        return self._request("call", ("env_is_wrapped", (wrapper_class, indices), {}))

    def _request(self, command: str, payload: Any) -> Any:
        assert not self._in_flight, f"{command!r} while a round is in flight"
        self._conn.send((command, payload))
        return self._receive_result()

    def _receive_result(self) -> Any:
        result, cpu_s, self._worker_peak_rss_mb = self._receive()
        self._worker_cpu_s = cpu_s - self._cpu_ready_s
        return result

    def _receive(self) -> Any:
        try:
            status, payload = self._conn.recv()
        except EOFError:
            raise RuntimeError(
                f"the collection worker (pid {self._process.pid}) died (exit code {self._process.exitcode})"
            ) from None
        if status == "error":
            raise payload
        return payload


def collect_from_worker(
    model: SAC,
    env: WorkerVecEnv,
    callback: BaseCallback,
    steps: int,
    replay_buffer: ReplayBuffer,
    learning_starts: int,
) -> RolloutReturn:
    """SB3's `collect_rollouts` for envs in a worker: take the round in flight (start one first if none is),
    start the next with today's actor, then store the taken round's steps one by one as SB3's loop does."""
    model.policy.set_training_mode(False)
    random_before = 0 if model.use_sde and model.use_sde_at_warmup else learning_starts
    if not env.round_in_flight:
        env.start_round(model, steps, model.num_timesteps, random_before)
    round_steps = env.finish_round()
    env.start_round(model, steps, model.num_timesteps + len(round_steps) * env.num_envs, random_before)
    callback.on_rollout_start()
    num_collected_steps = num_collected_episodes = 0
    for buffer_actions, new_obs, rewards, dones, infos in round_steps:
        model.num_timesteps += env.num_envs
        num_collected_steps += 1
        callback.update_locals(locals())  # the names SB3's loop gives its callback
        if not callback.on_step():
            return RolloutReturn(
                num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False
            )
        model._update_info_buffer(infos, dones)
        model._store_transition(replay_buffer, buffer_actions, new_obs, rewards, dones, infos)
        model._update_current_progress_remaining(model.num_timesteps, model._total_timesteps)
        model._on_step()
        finished = int(np.sum(dones))
        num_collected_episodes += finished
        model._episode_num += finished
    callback.on_rollout_end()
    return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=True)
