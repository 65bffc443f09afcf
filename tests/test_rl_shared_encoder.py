"""The shared-encoder SAC update against SB3's, on the real env with a tiny network and a real buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from vlmrl.rl.algorithms import policy_kwargs
from vlmrl.rl.extractor import BevStateExtractor
from vlmrl.rl.shared_encoder import SharedEncoderSAC
from vlmrl.rl.training import resolve_config
from vlmrl.worlds import make_env

KWARGS = {
    "features_extractor_class": BevStateExtractor,
    "features_extractor_kwargs": {"features_dim": 16, "cnn_channels": [4, 4, 8, 8, 8, 8]},
    "net_arch": [16, 16],
    "log_std_init": -3.0,
}
SETTINGS = {"buffer_size": 500, "learning_starts": 1_000, "batch_size": 16, "use_sde": True, "seed": 3}


def env():
    return make_env("grid_small", "regular", seed=3)


def make_pair(policy_kwargs: dict) -> tuple[SAC, SharedEncoderSAC]:
    """SB3's SAC with a filled buffer, and a SharedEncoderSAC holding the same weights and buffer.

    SB3's actor and target critic get the critic's encoder weights, so that both learners start from
    the same function (the shared learner has one encoder)."""
    sb3 = SAC("MultiInputPolicy", env(), policy_kwargs=dict(policy_kwargs), **SETTINGS)
    sb3.learn(200)  # fills the buffer: no update before learning_starts
    sb3.actor.features_extractor.load_state_dict(sb3.critic.features_extractor.state_dict())
    sb3.critic_target.load_state_dict(sb3.critic.state_dict())
    shared = SharedEncoderSAC("MultiInputPolicy", env(), policy_kwargs=dict(policy_kwargs), **SETTINGS)
    assert shared.actor.features_extractor is shared.critic.features_extractor
    shared.policy.load_state_dict(sb3.policy.state_dict())
    shared.replay_buffer = sb3.replay_buffer  # the same stored transitions (sampling reads only)
    shared.log_ent_coef.data.copy_(sb3.log_ent_coef.data)
    shared.set_logger(sb3.logger)
    return sb3, shared


@pytest.fixture
def pair():
    return make_pair(KWARGS)


def one_update(model) -> dict[str, float]:
    np.random.seed(11)  # the buffer's sample indices
    th.manual_seed(11)  # gSDE noise and sampled actions
    model.train(gradient_steps=1, batch_size=16)
    return dict(model.logger.name_to_value)


def parameters(*modules: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for module in modules for p in module.parameters()]


def test_one_update_agrees_with_sb3_where_it_should(pair):
    sb3, shared = pair
    before_target = parameters(*shared.critic_target.q_networks)
    before_ent = shared.log_ent_coef.item()
    before_actor_heads = parameters(shared.actor.mu)
    logged_sb3, logged_shared = one_update(sb3), one_update(shared)
    # Same batch, same noise, same starting function: the critic and entropy losses are SB3's ...
    assert logged_shared["train/critic_loss"] == pytest.approx(logged_sb3["train/critic_loss"], rel=1e-5)
    assert logged_shared["train/ent_coef_loss"] == pytest.approx(logged_sb3["train/ent_coef_loss"], rel=1e-5)
    # ... and the encoder moves exactly as SB3's critic encoder, by the critic loss alone.
    for mine, theirs in zip(
        parameters(shared.critic.features_extractor), parameters(sb3.critic.features_extractor), strict=True
    ):
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), rtol=1e-4, atol=1e-6)
    for mine, theirs in zip(
        parameters(*shared.critic.q_networks), parameters(*sb3.critic.q_networks), strict=True
    ):
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), rtol=1e-4, atol=1e-6)
    # The target network and the temperature are still updated, the actor still learns.
    moved = [
        not th.equal(a, b)
        for a, b in zip(before_target, parameters(*shared.critic_target.q_networks), strict=True)
    ]
    assert all(moved)
    assert shared.log_ent_coef.item() != before_ent
    assert any(
        not th.equal(a, b) for a, b in zip(before_actor_heads, parameters(shared.actor.mu), strict=True)
    )
    assert shared._n_updates == 1


def test_the_actor_loss_does_not_train_the_encoder(pair):
    _, shared = pair
    encoder = shared.actor.features_extractor
    actor_optimizer = shared.actor.optimizer
    steps = []
    original_step = actor_optimizer.step

    def recording_step(*args, **kwargs):
        steps.append([p.grad is not None for p in encoder.parameters()])
        return original_step(*args, **kwargs)

    actor_optimizer.step = recording_step
    one_update(shared)
    assert len(steps) == 2
    assert all(steps[0]), "the critic phase steps the encoder"
    assert not any(steps[1]), "the actor phase leaves the encoder alone"


def test_checkpoint_loads_with_sb3_and_acts_identically(pair, tmp_path):
    _, shared = pair
    one_update(shared)
    shared.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip", buffer_size=1)
    observations = [env().reset(seed=s)[0] for s in range(3)]
    for obs in observations:
        mine, _ = shared.predict(obs, deterministic=True)
        theirs, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_array_equal(mine, theirs)
    reloaded = SharedEncoderSAC.load(tmp_path / "model.zip", buffer_size=1)
    assert reloaded.actor.features_extractor is reloaded.critic.features_extractor


def test_the_temperature_can_learn_at_its_own_rate(pair, tmp_path):
    _, shared = pair
    shared.lr_schedule = lambda _progress: 1e-4
    shared.ent_coef_learning_rate = 3e-3
    before = shared.log_ent_coef.item()
    one_update(shared)
    assert shared.ent_coef_optimizer.param_groups[0]["lr"] == 3e-3
    assert shared.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    assert shared.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    # Adam's first step moves log(alpha) by its learning rate: the temperature's, not the schedule's.
    assert abs(shared.log_ent_coef.item() - before) == pytest.approx(3e-3, rel=1e-3)
    shared.save(tmp_path / "model.zip")
    assert SharedEncoderSAC.load(tmp_path / "model.zip", buffer_size=1).ent_coef_learning_rate == 3e-3


def test_the_shifted_update_encodes_shifted_bevs_and_keeps_the_setting(pair, tmp_path):
    """With bev_shift_px the encoder sees each sampled BEV (and next BEV) moved by whole pixels."""
    _, shared = pair
    shared.bev_shift_px = 2
    np.random.seed(11)
    batch = shared.replay_buffer.sample(16)
    seen: list[th.Tensor] = []
    hook = shared.actor.features_extractor.register_forward_pre_hook(
        lambda _module, args: seen.append(args[0]["bev"].detach().clone())
    )
    one_update(shared)  # samples the same rows: the same seed
    hook.remove()
    assert len(seen) >= 2
    for encoded, sampled in zip(
        seen[:2], (batch.observations["bev"], batch.next_observations["bev"]), strict=True
    ):
        originals = sampled.float().numpy() / 255.0
        moved = 0
        for image, original in zip(encoded.numpy(), originals, strict=True):
            padded = np.pad(original, ((0, 0), (2, 2), (2, 2)), mode="edge")
            size = original.shape[1]
            shifts = [
                (dy, dx)
                for dy in range(5)
                for dx in range(5)
                if np.allclose(padded[:, dy : dy + size, dx : dx + size], image)
            ]
            assert shifts, "every encoded BEV is a whole-pixel shift of the sampled one"
            moved += (2, 2) not in shifts
        assert moved > 0
    shared.save(tmp_path / "model.zip")
    assert SharedEncoderSAC.load(tmp_path / "model.zip", buffer_size=1).bev_shift_px == 2


def test_more_q_heads_follow_sb3_and_survive_a_checkpoint(tmp_path):
    """algo.sac.n_critics reaches SB3's policy; with four heads the update still matches SB3's (the target
    and the actor take the minimum of all four) and a checkpoint keeps them."""
    config = resolve_config("vlm_rl", ["algo.sac.n_critics=4"], "cpu")
    assert policy_kwargs(config)["n_critics"] == 4
    assert policy_kwargs(resolve_config("vlm_rl", [], "cpu"))["n_critics"] == 2
    sb3, shared = make_pair(KWARGS | {"n_critics": 4})
    assert len(shared.critic.q_networks) == len(shared.critic_target.q_networks) == 4
    logged_sb3, logged_shared = one_update(sb3), one_update(shared)
    assert logged_shared["train/critic_loss"] == pytest.approx(logged_sb3["train/critic_loss"], rel=1e-5)
    shared.save(tmp_path / "model.zip")
    assert len(SAC.load(tmp_path / "model.zip", buffer_size=1).critic.q_networks) == 4
