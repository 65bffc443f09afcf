"""The composition root: builds a World and a DrivingEnv by name (the only room that knows every world).

`make_env` is the entry point of the gymnasium id `vlmrl/Driving-v0` (registered on `import vlmrl`):
`gymnasium.make("vlmrl/Driving-v0", map="Town02.xodr", traffic="regular", eval_mode=False, seed=0)`.
"""

from __future__ import annotations

from typing import Any

from vlmrl.config import EnvConfig
from vlmrl.core.errors import UserError
from vlmrl.core.world import World
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.maps import load_map
from vlmrl.sim.world import SimWorld

WORLDS = ("sim", "carla")


def check_world(world: str) -> None:
    """UserError unless `world` names a world this installation can build."""
    if world not in WORLDS:
        raise UserError(f"unknown world {world!r}: use one of {', '.join(WORLDS)}")
    if world == "carla":
        raise UserError("world 'carla' (the CARLA server backend) is not built yet: use world 'sim'")


def make_world(world: str, map_source: str, *, seed: int | None = 0, **world_kwargs: Any) -> World:
    """The World named `world` on a shipped town's name or an .xodr path."""
    check_world(world)
    return SimWorld(load_map(map_source), seed=seed, **world_kwargs)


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
    map_source = map or EnvConfig.model_fields["map"].default
    built = make_world(world, map_source, seed=seed if seed is not None else 0, **(world_kwargs or {}))
    return DrivingEnv(
        built, traffic=traffic, eval_mode=eval_mode, seed=seed, render_mode=render_mode, **env_kwargs
    )
