"""SB3 SAC and PPO with labelled rewards, built from an ExperimentConfig.

Both are SB3's own algorithms: SAC gets a replay buffer that samples labelled rows only; PPO gets a
rollout buffer that waits for the rollout's labels before computing advantages, plus one hook that
sends each step to the labeller before it is stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch as th
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import update_learning_rate
from stable_baselines3.common.vec_env import VecEnv

from vlmrl.config import ExperimentConfig
from vlmrl.rl.buffers import LabelledReplayBuffer, LabelledRolloutBuffer
from vlmrl.rl.collector import WorkerVecEnv, collect_from_worker
from vlmrl.rl.extractor import BevStateExtractor, set_autocast_bf16, use_channels_last
from vlmrl.rl.labeller import RewardLabeller


@dataclass(frozen=True)
class DecaySchedule:
    """The reference's learning-rate schedule: final + (start - final) * progress_remaining**power."""

    start: float
    final: float
    power: float = 2.0

    def __call__(self, progress_remaining: float) -> float:
        return self.final + (self.start - self.final) * progress_remaining**self.power


class LabelledSAC(SAC):
    """SAC whose replay buffer gets its rewards from a RewardLabeller."""

    replay_buffer: LabelledReplayBuffer
    # The temperature's own constant learning rate; None: the actor's and critic's schedule, as SB3.
    ent_coef_learning_rate: float | None = None

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """SB3's schedule for every optimizer but the temperature's, when that has its own rate."""
        optimizers = optimizers if isinstance(optimizers, list) else [optimizers]
        if self.ent_coef_learning_rate is not None and self.ent_coef_optimizer is not None:
            optimizers = [opt for opt in optimizers if opt is not self.ent_coef_optimizer]
            update_learning_rate(self.ent_coef_optimizer, self.ent_coef_learning_rate)
        super()._update_learning_rate(optimizers)

    def attach_labeller(self, labeller: RewardLabeller) -> None:
        """Route stored transitions through the labeller; SAC samples only labelled rows."""
        self.replay_buffer.attach(labeller)

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """SB3's collection; with the envs in a collection worker, the worker's last round (`vlmrl.rl.collector`)."""
        if isinstance(env, WorkerVecEnv):
            assert action_noise is None and train_freq.unit == TrainFrequencyUnit.STEP
            return collect_from_worker(
                self, env, callback, train_freq.frequency, replay_buffer, learning_starts
            )
        return super().collect_rollouts(
            env, callback, train_freq, replay_buffer, action_noise, learning_starts, log_interval
        )


class LabelledPPO(PPO):
    """PPO whose rollouts are labelled by a RewardLabeller before returns and advantages are computed."""

    rollout_buffer: LabelledRolloutBuffer

    def attach_labeller(self, labeller: RewardLabeller) -> None:
        """Route collected steps through the labeller; returns wait for their rewards."""
        self.rollout_buffer.attach(labeller)

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: Any = None) -> None:
        # Called once per collected step, right before the step is added to the rollout buffer.
        super()._update_info_buffer(infos, dones)
        self.rollout_buffer.submit_step(infos)


def policy_kwargs(config: ExperimentConfig) -> dict[str, Any]:
    """SB3 policy arguments from the config: the BEV extractor, network sizes, Q heads, gSDE settings."""
    algo = config.algo
    kwargs: dict[str, Any] = {
        "features_extractor_class": BevStateExtractor,
        "features_extractor_kwargs": {
            "features_dim": algo.features_dim,
            "cnn_channels": list(algo.cnn_channels),
            "autocast_bf16": algo.autocast_bf16,
        },
    }
    # Fused Adam: the same update as SB3's default Adam in one kernel per step (about 20 % of a CPU
    # SAC gradient step went to the per-tensor Adam loop). PPO keeps SB3's eps for its Adam.
    if algo.name == "sac":
        kwargs |= {
            "net_arch": list(algo.net_arch),
            "log_std_init": algo.sac.log_std_init,
            "n_critics": algo.sac.n_critics,
        }
        kwargs["optimizer_kwargs"] = {"fused": True}
    else:
        kwargs["net_arch"] = {"pi": list(algo.net_arch), "vf": list(algo.net_arch)}
        kwargs["optimizer_kwargs"] = {"eps": 1e-5, "fused": True}
    return kwargs


def build_model(config: ExperimentConfig, env: VecEnv, device: str) -> LabelledSAC | LabelledPPO:
    """A fresh SB3 model for the config's algorithm (labeller attached separately)."""
    algo = config.algo
    common = {
        "policy": "MultiInputPolicy",
        "env": env,
        "gamma": algo.gamma,
        "policy_kwargs": policy_kwargs(config),
        "seed": config.seed,
        "device": device,
        "verbose": 0,
    }
    if algo.name == "sac":
        sac = algo.sac
        model = sac_class(config)(
            learning_rate=DecaySchedule(sac.learning_rate, sac.learning_rate_final, algo.lr_schedule_power),
            buffer_size=sac.buffer_size,
            learning_starts=sac.learning_starts,
            batch_size=sac.batch_size,
            tau=sac.tau,
            train_freq=(sac.train_freq, "step"),
            gradient_steps=sac.gradient_steps,
            replay_buffer_class=LabelledReplayBuffer,
            replay_buffer_kwargs={
                "n_steps": sac.n_steps,
                "gamma": algo.gamma,
                "crash_share": sac.crash_share,
                "crash_window_steps": sac.crash_window_steps,
            },
            ent_coef=sac.ent_coef,
            target_entropy=sac.target_entropy,
            use_sde=sac.use_sde,
            sde_sample_freq=sac.sde_sample_freq,
            **common,
        )
        model.ent_coef_learning_rate = sac.ent_coef_learning_rate
        if sac.bev_shift_px:
            model.bev_shift_px = sac.bev_shift_px  # type: ignore[attr-defined]  # SharedEncoderSAC's
    else:
        ppo = algo.ppo
        model = LabelledPPO(
            learning_rate=DecaySchedule(ppo.learning_rate, ppo.learning_rate_final, algo.lr_schedule_power),
            n_steps=ppo.n_steps,
            batch_size=ppo.batch_size,
            n_epochs=ppo.n_epochs,
            gae_lambda=ppo.gae_lambda,
            clip_range=ppo.clip_range,
            ent_coef=ppo.ent_coef,
            vf_coef=ppo.vf_coef,
            max_grad_norm=ppo.max_grad_norm,
            rollout_buffer_class=LabelledRolloutBuffer,
            **common,
        )
    use_channels_last(model)
    return model


def sac_class(config: ExperimentConfig) -> type[LabelledSAC]:
    """The SAC learner a config selects: SB3's update, or the shared-encoder one."""
    if config.algo.sac.shared_encoder:
        from vlmrl.rl.shared_encoder import SharedEncoderSAC

        return SharedEncoderSAC
    return LabelledSAC


def load_model(config: ExperimentConfig, path: str, env: VecEnv, device: str) -> LabelledSAC | LabelledPPO:
    """A saved model, bound to `env`, its extractor's precision as the config says (see
    `profiles.refit_to_this_machine`)."""
    cls = sac_class(config) if config.algo.name == "sac" else LabelledPPO
    model = cls.load(path, env=env, device=device)
    set_autocast_bf16(model, config.algo.autocast_bf16)
    use_channels_last(model)
    return model
