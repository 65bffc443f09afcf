"""SAC with one BEV encoder trained by the critic and read, detached, by the actor (as DrQ-v2 does).

SB3's SAC gives the actor, the critic and the target critic a CNN each: one gradient step runs the CNN
five times forward and three times backward. Here the policy is built with SB3's
`share_features_extractor=True`, so the actor and the critic hold the same encoder module, and `train()`
routes its gradients DrQ-v2's way: each batch's observations are encoded once (with gradient, for the
critic loss), its next observations once (without, for the target), and the actor learns on the
detached features. Per gradient step that is two encoder passes forward and one backward.

The optimizers stay SB3's, so a checkpoint loads with `stable_baselines3.SAC.load` and acts the same:
the encoder's parameters sit in the actor's optimizer (SB3's layout for a shared extractor), which is
stepped once right after the critic loss (moving only the encoder, the actor's own layers having no
gradient yet) and once after the actor loss (moving only the actor's layers, the encoder's gradient
having been cleared). The target critic's own copy of the encoder is kept in step by the usual Polyak
update but not used: the next observations' features come from the online encoder, as in DrQ-v2.
With `bev_shift_px` the observations and next observations of each batch are randomly shifted first,
each image by its own offset (DrQ's augmentation, `vlmrl.rl.augment`); acting never is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch as th
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor
from torch.nn import functional as F

from vlmrl.rl.algorithms import LabelledSAC
from vlmrl.rl.augment import random_shift


def action_log_prob_from_features(actor: Actor, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """SB3's `Actor.action_log_prob` on features already extracted (a sampled action and its log-prob)."""
    latent_pi = actor.latent_pi(features)
    mean_actions = actor.mu(latent_pi)
    if actor.use_sde:
        return actor.action_dist.log_prob_from_params(mean_actions, actor.log_std, latent_sde=latent_pi)
    log_std = th.clamp(actor.log_std(latent_pi), LOG_STD_MIN, LOG_STD_MAX)  # type: ignore[operator]
    return actor.action_dist.log_prob_from_params(mean_actions, log_std)


def q_values(q_networks: Sequence[th.nn.Module], features: th.Tensor, actions: th.Tensor) -> list[th.Tensor]:
    """Each Q head on (features, actions): SB3's `ContinuousCritic.forward` after its extractor."""
    inputs = th.cat([features, actions], dim=1)
    return [q_net(inputs) for q_net in q_networks]


class SharedEncoderSAC(LabelledSAC):
    """LabelledSAC whose gradient step encodes each observation once (see the module docstring)."""

    # Random shift of each sampled BEV by up to this many pixels (`algo.sac.bev_shift_px`; 0: none).
    bev_shift_px: int = 0

    def _augmented(self, observations: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """A sampled batch with its BEVs randomly shifted (DrQ), the vector inputs as they are."""
        return observations | {"bev": random_shift(observations["bev"], self.bev_shift_px)}

    def _setup_model(self) -> None:
        self.policy_kwargs["share_features_extractor"] = True
        super()._setup_model()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """`gradient_steps` SAC updates on labelled batches: entropy, critic (and encoder), actor, target."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        encoder = self.actor.features_extractor
        ent_coef_losses, ent_coefs, actor_losses, critic_losses = [], [], [], []
        for gradient_step in range(gradient_steps):
            batch = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            discounts = batch.discounts if batch.discounts is not None else self.gamma
            if self.use_sde:
                self.actor.reset_noise()
            features = self.actor.extract_features(self._augmented(batch.observations), encoder)
            with th.no_grad():
                next_features = self.actor.extract_features(self._augmented(batch.next_observations), encoder)
            actions_pi, log_prob = action_log_prob_from_features(self.actor, features.detach())
            log_prob = log_prob.reshape(-1, 1)

            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())

            with th.no_grad():
                next_actions, next_log_prob = action_log_prob_from_features(self.actor, next_features)
                next_q = th.cat(q_values(self.critic_target.q_networks, next_features, next_actions), dim=1)
                next_q = th.min(next_q, dim=1, keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = batch.rewards + (1 - batch.dones) * discounts * next_q
            current_q = q_values(self.critic.q_networks, features, batch.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            self.actor.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()  # the Q heads
            self.actor.optimizer.step()  # the encoder: the actor's own layers have no gradient yet

            q_pi = th.cat(q_values(self.critic.q_networks, features.detach(), actions_pi), dim=1)
            actor_loss = (ent_coef * log_prob - th.min(q_pi, dim=1, keepdim=True)[0]).mean()
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()  # drops the encoder's critic gradient, already applied
            actor_loss.backward()
            self.actor.optimizer.step()  # the actor's layers: the encoder has no gradient now

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if ent_coef_losses:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
