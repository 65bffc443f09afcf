"""The presets by name, and the env that runs one of them."""

from __future__ import annotations

from typing import Any

from vlmrl.maps import load_map
from vlmrl.scenarios import SCENARIO_NAMES, WALKER_SCENARIOS, check_scenario_name
from vlmrl.scenarios.base import Scenario
from vlmrl.scenarios.blocked_junction import BlockedJunction
from vlmrl.scenarios.cut_in import CutIn
from vlmrl.scenarios.env import ScenarioEnv
from vlmrl.scenarios.pedestrian_behind_parked_car import PedestrianBehindParkedCar
from vlmrl.scenarios.queue_ahead import QueueAhead
from vlmrl.scenarios.red_light_runner import RedLightRunner
from vlmrl.sim.world import SimWorld

SCENARIOS: dict[str, type[Scenario]] = {
    cls.name: cls for cls in (CutIn, RedLightRunner, PedestrianBehindParkedCar, QueueAhead, BlockedJunction)
}
assert tuple(SCENARIOS) == SCENARIO_NAMES, "vlmrl.scenarios.SCENARIO_NAMES must list the registry"
assert tuple(n for n, c in SCENARIOS.items() if c.scripted_walkers) == WALKER_SCENARIOS, (
    "vlmrl.scenarios.WALKER_SCENARIOS must list the presets with scripted walkers"
)


def get_scenario(name: str) -> Scenario:
    """A fresh instance of the preset `name` (UserError listing the presets if unknown)."""
    check_scenario_name(name)
    return SCENARIOS[name]()


def make_scenario_env(
    name: str,
    map: str | None = None,
    *,
    traffic: str | int | None = None,
    seed: int | None = 0,
    traffic_lights: str | None = None,
    pedestrians: int | None = None,
    **env_kwargs: Any,
) -> ScenarioEnv:
    """A ScenarioEnv for preset `name` on `map` (default: the preset's town); background traffic, lights
    mode and walkers are the preset's unless given; UserError when the map cannot host it. The world's
    lights cycle when the preset needs them even if the ego observes none (a checkpoint trained with
    env.traffic_lights off keeps its observation)."""
    scenario = get_scenario(name)
    graph = load_map(map or scenario.default_map)
    lights = scenario.traffic_lights if traffic_lights is None else traffic_lights
    cycling = lights != "off" or scenario.traffic_lights != "off"
    world = SimWorld(graph, seed=seed if seed is not None else 0, traffic_lights=cycling)
    return ScenarioEnv(
        world,
        scenario,
        traffic=scenario.traffic if traffic is None else traffic,
        traffic_lights=lights,
        pedestrians=scenario.pedestrians if pedestrians is None else pedestrians,
        seed=seed,
        **env_kwargs,
    )
