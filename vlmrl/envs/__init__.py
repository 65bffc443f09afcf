"""The driving environment (gymnasium) shared by the embedded simulator and CARLA.

`DrivingEnv` and `make_env` are imported lazily, so that `vlmrl.envs.state` (used by every room)
stays a light import.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DrivingEnv", "make_env"]


def __getattr__(name: str) -> Any:
    if name == "DrivingEnv":
        from vlmrl.envs.driving_env import DrivingEnv

        return DrivingEnv
    if name == "make_env":
        from vlmrl.envs.factory import make_env

        return make_env
    raise AttributeError(f"module 'vlmrl.envs' has no attribute {name!r}")
