"""The composition root: builds a World and a DrivingEnv by name (the only room that knows every world).

`make_env` is the entry point of the gymnasium id `vlmrl/Driving-v0` (registered on `import vlmrl`):
`gymnasium.make("vlmrl/Driving-v0", map="Town02.xodr", traffic="regular", eval_mode=False, seed=0)`;
`traffic_lights="observe"|"obey"` makes the embedded simulator cycle its lights (its background traffic
then obeys them), `pedestrians=N` puts N walkers on the sidewalks (the env asks the world for them).
With `world="carla"`, `world_kwargs` may hold `carla` (a CarlaConfig: server, ports, frame source) and
`rank` (which parallel env, for its ports); `validation_carla` is the server validation uses beside them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlmrl.config import TRAFFIC_LIGHT_MODES, CarlaConfig, EnvConfig
from vlmrl.core.errors import UserError
from vlmrl.core.world import World
from vlmrl.envs.driving_env import DrivingEnv
from vlmrl.maps import load_map
from vlmrl.sim.world import SimWorld

WORLDS = ("sim", "carla")


def check_world(
    world: str, carla: CarlaConfig | None = None, n_envs: int = 1, *, validation: bool = False
) -> None:
    """UserError unless `world` names a world this installation can build; for CARLA with `carla` given,
    also unless each env's server answers (or can be started), naming host, port and how to start CARLA;
    with `validation`, the validation server too (`validation_carla`: the slot after the n_envs envs')."""
    if world not in WORLDS:
        raise UserError(f"unknown world {world!r}: use one of {', '.join(WORLDS)}")
    if world == "carla":
        from vlmrl.carla.client import carla_module

        carla_module()
        if carla is not None:
            check_carla_servers(carla, n_envs, validation=validation)


def check_carla_servers(carla: CarlaConfig, n_envs: int = 1, *, validation: bool = False) -> None:
    """UserError unless a server answers on each env's port (and, with `validation`, on the validation
    server's), or vlmrl may start one there (launch auto, a local host and a CARLA root from
    carla.carla_root or $CARLA_ROOT). Every port is worked out before any is probed, so a config that
    cannot work fails at once rather than after a connection timeout."""
    from vlmrl.carla.client import connect
    from vlmrl.carla.server import carla_root, find_launcher, is_local

    ports = server_ports(carla, n_envs, validation=validation)
    root = carla_root(carla.carla_root)
    if carla.launch == "auto" and root is not None and is_local(carla.host):
        find_launcher(root)
        return
    for port in ports:
        connect(carla.host, port, min(carla.timeout_s, 5.0))


def server_ports(carla: CarlaConfig, n_envs: int, *, validation: bool = False) -> list[int]:
    """The server port of each of `n_envs` training envs, then, with `validation`, the validation
    server's; UserError for a port out of range (port_for checks the Traffic Manager's too)."""
    ports = [carla.port_for(rank) for rank in range(n_envs)]
    if validation:
        ports.append(validation_carla(carla, n_envs).port)
    return ports


def validation_carla(carla: CarlaConfig, n_envs: int) -> CarlaConfig:
    """The CARLA config validation runs on while training with `n_envs` envs: the next port slot after
    theirs (`carla.port_for(n_envs)`, Traffic Manager likewise) as its only server. Never a training env's
    server: a second client there would reload and reconfigure the world that env ticks."""
    if carla.ports is not None and len(carla.ports) <= n_envs:
        raise UserError(
            f"carla.ports lists {len(carla.ports)} port(s) for {n_envs} env(s), but validation needs a CARLA "
            "server of its own: add one more port (the last is validation's) or set train.validate_every=0"
        )
    try:
        port = carla.port_for(n_envs)
    except UserError as exc:
        raise UserError(
            f"validation's CARLA server (slot {n_envs}, after the training envs'): {exc}"
        ) from None
    return carla.model_copy(update={"port": port, "ports": None})


class CameraFrameEnv(DrivingEnv):
    """DrivingEnv whose VLM frame is the CARLA world's top-down RGB camera (carla.frame_source: camera)."""

    def __init__(self, world: Any, **kwargs: Any) -> None:
        super().__init__(world, **kwargs)
        self.camera_world = world

    def vlm_frame(self) -> np.ndarray:
        """The camera's image of the current step, (S, S, 3) uint8 (fetched once per step)."""
        if self._frame is None:
            self._frame = self.camera_world.camera_frame()
        return self._frame


def make_world(world: str, map_source: str, *, seed: int | None = 0, **world_kwargs: Any) -> World:
    """The World named `world` on a shipped town's name or an .xodr path (CARLA: or carla.town's level)."""
    check_world(world)
    if world == "carla":
        from vlmrl.carla import CarlaWorld

        return CarlaWorld(map_source, world_kwargs.pop("carla", None), seed=seed, **world_kwargs)
    return SimWorld(load_map(map_source), seed=seed, **world_kwargs)


def make_env(
    map: str | None = None,
    traffic: str | int = "regular",
    *,
    world: str = "sim",
    traffic_lights: str = "off",
    pedestrians: int = 0,
    eval_mode: bool = False,
    seed: int | None = None,
    render_mode: str | None = None,
    world_kwargs: dict[str, Any] | None = None,
    **env_kwargs: Any,
) -> DrivingEnv:
    """A DrivingEnv on a fresh world: `map` is a shipped town's name or an .xodr path (default: the config's);
    `traffic_lights` (off|observe|obey) and `pedestrians` as env.traffic_lights and env.pedestrians."""
    if traffic_lights not in TRAFFIC_LIGHT_MODES:
        raise UserError(
            f"unknown traffic_lights {traffic_lights!r}: use one of {', '.join(TRAFFIC_LIGHT_MODES)}"
        )
    map_source = map or EnvConfig.model_fields["map"].default
    world_kwargs = dict(world_kwargs or {})
    if world == "sim" and traffic_lights != "off":  # CARLA's own lights always cycle
        world_kwargs["traffic_lights"] = True
    built = make_world(world, map_source, seed=seed if seed is not None else 0, **world_kwargs)
    env_class = DrivingEnv
    if getattr(built, "frame_source", "bev") == "camera":
        env_class = CameraFrameEnv
    try:
        return env_class(
            built,
            traffic=traffic,
            traffic_lights=traffic_lights,
            pedestrians=pedestrians,
            eval_mode=eval_mode,
            seed=seed,
            render_mode=render_mode,
            **env_kwargs,
        )
    except BaseException:
        built.close()  # a CARLA world holds actors and maybe a server: never leak them
        raise
