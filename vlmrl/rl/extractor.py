"""The policy's feature extractor: a six-layer CNN on the BEV masks plus MLPs on the state and waypoints.

The layout is the paper's (Sec. 4, reference spec 3.5): six conv layers (kernels 5,5,5,3,3,3, strides
2,2,2,2,2,1) with ReLU, a linear layer to `features_dim`, and the vector inputs concatenated after it.
Unlike the reference, convolutions are padded (so a 56 px BEV keeps a 2 x 2 map at the end instead of
running out of pixels), and the vector inputs pass through a small MLP each instead of being
concatenated raw. The env already scales `state` to about [-1, 1]; waypoints come in metres (1 m apart,
so the 15 span about 15 m) and are divided by `WAYPOINT_SCALE_M`.
"""

from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

KERNELS = (5, 5, 5, 3, 3, 3)
STRIDES = (2, 2, 2, 2, 2, 1)
VECTOR_FEATURES = 32  # width of each of the state and waypoint MLPs
WAYPOINT_SCALE_M = 10.0


def bev_cnn(in_channels: int, channels: list[int]) -> nn.Sequential:
    """The six padded conv layers with ReLU, flattened."""
    if len(channels) != len(KERNELS):
        raise ValueError(f"the BEV CNN has {len(KERNELS)} conv layers; got {len(channels)} channel widths")
    layers: list[nn.Module] = []
    width = in_channels
    for out, kernel, stride in zip(channels, KERNELS, STRIDES, strict=True):
        layers += [nn.Conv2d(width, out, kernel, stride, padding=kernel // 2), nn.ReLU()]
        width = out
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


class BevStateExtractor(BaseFeaturesExtractor):
    """Dict(bev, state, waypoints) -> concat(CNN(bev) -> features_dim, MLP(state), MLP(waypoints))."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        features_dim: int = 256,
        cnn_channels: list[int] | None = None,
        autocast_bf16: bool = False,
    ) -> None:
        bev_space = observation_space["bev"]
        super().__init__(observation_space, features_dim + 2 * VECTOR_FEATURES)
        self.autocast_bf16 = autocast_bf16
        self.cnn = bev_cnn(bev_space.shape[0], cnn_channels or [8, 16, 32, 64, 128, 256])
        with torch.no_grad():
            flat = self.cnn(torch.zeros(1, *bev_space.shape)).shape[1]
        self.bev_head = nn.Sequential(nn.Linear(flat, features_dim), nn.ReLU())
        n_state = int(np.prod(observation_space["state"].shape))
        n_waypoints = int(np.prod(observation_space["waypoints"].shape))
        self.state_mlp = nn.Sequential(nn.Linear(n_state, VECTOR_FEATURES), nn.ReLU())
        self.waypoint_mlp = nn.Sequential(nn.Linear(n_waypoints, VECTOR_FEATURES), nn.ReLU())

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """Features of a batch: CNN over the BEV masks, concatenated with the state and waypoint MLPs.

        SB3 has already scaled the uint8 masks to [0, 1] (the BEV is an image space). The batch goes in
        channels-last, the layout `use_channels_last` gives the weights."""
        bev = observations["bev"].contiguous(memory_format=torch.channels_last)
        with torch.autocast(bev.device.type, dtype=torch.bfloat16, enabled=self.autocast_bf16):
            image = self.bev_head(self.cnn(bev))
        state = self.state_mlp(observations["state"].flatten(1))
        waypoints = self.waypoint_mlp(observations["waypoints"].flatten(1) / WAYPOINT_SCALE_M)
        return torch.cat([image.float(), state, waypoints], dim=1)


def set_autocast_bf16(model, enabled: bool) -> None:
    """Run an SB3 model's BEV extractors under bf16 autocast or not, and record it for the model's next save
    (SB3's `load` restores the setting the model was saved with, whatever the machine)."""
    kwargs = model.policy_kwargs.get("features_extractor_kwargs")
    if kwargs is not None and "autocast_bf16" in kwargs:
        kwargs["autocast_bf16"] = enabled
    for module in model.policy.modules():
        if isinstance(module, BevStateExtractor):
            module.autocast_bf16 = enabled


def use_channels_last(model) -> None:
    """Store an SB3 model's BEV convolution weights channels-last, oneDNN's preferred layout (faster CPU CNN
    passes, measured in docs/results). Called after SB3 has built or loaded the policy: PPO's orthogonal
    init needs the default layout. Saved checkpoints load as before, into either layout.

    The optimizers' moment tensors follow their weights: a fused Adam steps over raw memory, so moments in
    another layout (as a checkpoint saved before this layout loads them) give a silently wrong update."""
    for module in model.policy.modules():
        if isinstance(module, BevStateExtractor):
            module.cnn.to(memory_format=torch.channels_last)
    for name in model._get_torch_save_params()[0]:
        optimizer = recursive_getattr(model, name)
        if not isinstance(optimizer, torch.optim.Optimizer):
            continue
        for param, state in optimizer.state.items():
            if param.dim() == 4 and param.is_contiguous(memory_format=torch.channels_last):
                for key, value in state.items():
                    if torch.is_tensor(value) and value.shape == param.shape:
                        state[key] = value.contiguous(memory_format=torch.channels_last)
