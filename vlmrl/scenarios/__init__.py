"""Scenario presets like CARLA ScenarioRunner's, on the embedded simulator: seeded, reproducible episodes
in which a scripted actor creates one hazard for the ego (`vlmrl drive --scenario`, `vlmrl eval --scenarios`).

Each preset finds its spots on the map's lane graph (see its module); `registry.make_scenario_env` builds
the env. This module only names them, so that the CLI can check names without loading the simulator.
"""

from __future__ import annotations

from vlmrl.core.errors import UserError

ALL = "all"
SCENARIO_NAMES = (  # registry.SCENARIOS's order
    "cut_in",
    "red_light_runner",
    "pedestrian_behind_parked_car",
    "queue_ahead",
    "blocked_junction",
)
# Presets whose own script puts walkers: their pedestrian collisions count whatever env.pedestrians.
WALKER_SCENARIOS = ("pedestrian_behind_parked_car",)


def scenario_names(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The presets named (`all`: every one, in SCENARIO_NAMES' order); UserError for an unknown or
    repeated name."""
    if ALL in names:
        if len(names) > 1:
            raise UserError(f"give scenario names or {ALL!r}, not both ({' '.join(names)})")
        return SCENARIO_NAMES
    if len(set(names)) != len(names):
        raise UserError(f"a scenario is named twice: {' '.join(names)}")
    for name in names:
        check_scenario_name(name)
    return tuple(names)


def check_scenario_name(name: str) -> None:
    """UserError listing the presets unless `name` is one."""
    if name not in SCENARIO_NAMES:
        raise UserError(f"unknown scenario {name!r}: use one of {', '.join(SCENARIO_NAMES)} (or {ALL})")
