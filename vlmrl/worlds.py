"""Building worlds and envs by name: the one place where `vlmrl.envs` reaches for a World implementation.

`make_env` is the entry point of the gymnasium id `vlmrl/Driving-v0`:
`gymnasium.make("vlmrl/Driving-v0", map="Town02.xodr", traffic="regular", eval_mode=False, seed=0)`.
"""

from __future__ import annotations

from typing import Any

from vlmrl.config import EnvConfig
from vlmrl.core.errors import UserError
from vlmrl.envs.driving_env import DrivingEnv

WORLDS = ("sim", "carla")


def make_world(config: EnvConfig, *, seed: int | None = 0, **world_kwargs: Any):
    """The World named by `config.world` on `config.map` (the embedded simulator unless 'carla')."""
    from vlmrl.maps import load_map

    graph = load_map(config.map)
    if config.world == "sim":
        from vlmrl.sim.world import SimWorld

        return SimWorld(graph, seed=seed, **world_kwargs)
    try:
        from vlmrl.carla.world import CarlaWorld
    except ImportError:
        raise UserError("world 'carla' is not available in this installation: use world 'sim'") from None
    return CarlaWorld(graph, **world_kwargs)


def make_env(
    map: str | None = None,
    traffic: str | int = "regular",
    *,
    world: str = "sim",
    eval_mode: bool = False,
    seed: int | None = None,
    render_mode: str | None = None,
    world_kwargs: dict[str, Any] | None = None,
    **env_kwargs: Any,
) -> DrivingEnv:
    """A DrivingEnv on a fresh world: `map` is a shipped town's name or an .xodr path (default: the config's)."""
    if world not in WORLDS:
        raise UserError(f"unknown world {world!r}: use one of {', '.join(WORLDS)}")
    config = EnvConfig(world=world, map=map or EnvConfig().map)
    built = make_world(config, seed=seed if seed is not None else 0, **(world_kwargs or {}))
    return DrivingEnv(
        built, traffic=traffic, eval_mode=eval_mode, seed=seed, render_mode=render_mode, **env_kwargs
    )
