"""The driving environment (gymnasium) over any World: routes, observations, DrivingState, termination.

Worlds are built and the gymnasium id registered by the composition root, `vlmrl.worlds`.
"""

from vlmrl.envs.driving_env import DrivingEnv

__all__ = ["DrivingEnv"]
