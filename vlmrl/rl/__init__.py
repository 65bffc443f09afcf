"""Reinforcement learning: reward labelling, relabelled SB3 buffers, SAC/PPO builders, the train command."""
