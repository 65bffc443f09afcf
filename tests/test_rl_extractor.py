"""The BEV extractor's channels-last layout changes speed, not learning: a checkpoint saved in the default
layout (fused Adam moments included) acts and updates the same after `use_channels_last`."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import SAC

from vlmrl.rl.extractor import BevStateExtractor, use_channels_last
from vlmrl.worlds import make_env

KWARGS = {
    "features_extractor_class": BevStateExtractor,
    "features_extractor_kwargs": {"features_dim": 16, "cnn_channels": [4, 4, 8, 8, 8, 8]},
    "net_arch": [16, 16],
    "optimizer_kwargs": {"fused": True},
}


def env():
    return make_env("grid_small", "regular", seed=3)


def conv_weights(model) -> list[th.Tensor]:
    return [module.weight for module in model.policy.modules() if isinstance(module, th.nn.Conv2d)]


def test_a_default_layout_checkpoint_acts_and_updates_the_same_channels_last(tmp_path):
    trained = SAC(
        "MultiInputPolicy",
        env(),
        policy_kwargs=KWARGS,
        buffer_size=500,
        learning_starts=100,
        batch_size=16,
        learning_rate=1e-2,
        seed=3,
    )
    trained.learn(150)  # 50 updates: Adam moments in the default layout, as older checkpoints hold them
    assert all(w.is_contiguous() for w in conv_weights(trained))
    trained.save(tmp_path / "model.zip")
    default, fast = (SAC.load(tmp_path / "model.zip", env=env()) for _ in range(2))
    use_channels_last(fast)
    assert all(w.is_contiguous(memory_format=th.channels_last) for w in conv_weights(fast))
    for model in (default, fast):
        model.replay_buffer = trained.replay_buffer
        model.set_logger(trained.logger)
    obs = env().reset(seed=1)[0]
    np.testing.assert_allclose(
        fast.predict(obs, deterministic=True)[0], default.predict(obs, deterministic=True)[0], atol=1e-5
    )
    for model in (default, fast):
        np.random.seed(5)
        th.manual_seed(5)
        model.train(gradient_steps=3, batch_size=16)
    for mine, theirs in zip(fast.policy.parameters(), default.policy.parameters(), strict=True):
        np.testing.assert_allclose(mine.detach().numpy(), theirs.detach().numpy(), atol=1e-5)
