"""Rewards: expert rewards, VLM semantic scores, hierarchical synthesis, all registered by name.

`create_reward_method("vlm_rl", {...})` builds a configured method; `REGISTRY` lists every one.
"""

from vlmrl.rewards import expert, vlm_methods
from vlmrl.rewards.base import (
    REGISTRY,
    RewardMethod,
    RewardParams,
    create_reward_method,
    reward_method_from_config,
)

__all__ = [
    "REGISTRY",
    "RewardMethod",
    "RewardParams",
    "create_reward_method",
    "expert",
    "reward_method_from_config",
    "vlm_methods",
]
