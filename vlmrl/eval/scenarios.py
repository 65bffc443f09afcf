"""Evaluation on scenario presets (`vlmrl eval --scenarios`): the protocol's episodes, one per preset, map,
density, seed and repeat, each at the preset spot drawn from its episode seed.

A scenario task is an EpisodeTask with `scenario` set and `route_index` = the spot (start, goal and
route length are the spot's route). Its record is a ScenarioEpisode: the RouteEpisode plus the preset's
outcome (was its actor released, did its event happen). eval.json gains `scenarios`: the spots used
and a summary row per preset, map and density (the protocol's metrics plus the event rate).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlmrl.eval.protocol import (
    EpisodeTask,
    EvalSettings,
    PolicySpec,
    episode_seed,
    evaluation_document,
    json_ready,
    summary_row,
)
from vlmrl.metrics import SUCCESS_RADIUS_M, RouteEpisode
from vlmrl.scenarios import WALKER_SCENARIOS


@dataclass
class ScenarioEpisode(RouteEpisode):
    """A RouteEpisode of a scenario preset, with the preset's outcome."""

    scenario: str = ""
    outcome: dict[str, Any] = field(default_factory=dict)


def scenario_record(record: RouteEpisode, outcome: dict[str, Any]) -> ScenarioEpisode:
    """The episode's record with its scenario outcome (from ScenarioEnv.outcome())."""
    return ScenarioEpisode(**vars(record), scenario=str(outcome["scenario"]), outcome=outcome)


def scenario_env(task: EpisodeTask):
    """The ScenarioEnv of a scenario task: the task's observation of lights, its walkers and BEV (the
    policy's settings; the preset's world runs its lights either way)."""
    from vlmrl.scenarios.registry import make_scenario_env

    assert task.scenario is not None  # only scenario tasks come here
    return make_scenario_env(
        task.scenario,
        task.map,
        traffic=task.traffic,
        seed=0,  # every episode's reset reseeds the world, as in eval_env
        traffic_lights=task.traffic_lights,
        pedestrians=task.pedestrians,
        bev_coverage=task.bev_coverage,
        success_radius_m=SUCCESS_RADIUS_M,
    )


def preset_maps_and_traffic(names: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The presets' own towns and densities (each once, in the presets' order)."""
    from vlmrl.scenarios.registry import get_scenario

    presets = [get_scenario(name) for name in names]
    maps = tuple(dict.fromkeys(p.default_map for p in presets))
    return maps, tuple(dict.fromkeys(p.traffic for p in presets))


def plan_scenario_tasks(
    names: tuple[str, ...], settings: EvalSettings, traffic_given: bool
) -> tuple[list[EpisodeTask], dict[str, dict[str, list[dict[str, Any]]]]]:
    """Every scenario episode (preset, map, density, seed, repeat) and, per preset and map, its spots
    used ({index, start, goal}); UserError for a map that cannot host a preset."""
    from vlmrl.maps import load_map
    from vlmrl.scenarios.registry import get_scenario

    tasks: list[EpisodeTask] = []
    used: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for name in names:
        scenario = get_scenario(name)
        densities = settings.traffic if traffic_given else (scenario.traffic,)
        for map_name in settings.maps:
            spots = scenario.spots(load_map(map_name))
            chosen: dict[int, dict[str, Any]] = {}
            for density in densities:
                for seed in settings.seeds:
                    for repeat in range(settings.episodes_per_route):
                        world_seed = episode_seed(seed, 0, repeat)
                        index = int(np.random.default_rng(world_seed).integers(len(spots)))
                        spot = spots[index]
                        chosen[index] = {"index": index, "start": spot.start, "goal": spot.goal}
                        tasks.append(
                            EpisodeTask(
                                map=map_name,
                                traffic=density,
                                seed=seed,
                                route_index=index,
                                repeat=repeat,
                                start=spot.start,
                                goal=spot.goal,
                                episode_seed=world_seed,
                                route_length_m=spot.route_length_m,
                                world=settings.world,
                                max_steps=settings.max_steps,
                                traffic_lights=settings.traffic_lights,
                                pedestrians=settings.pedestrians,
                                bev_coverage=settings.bev_coverage,
                                scenario=name,
                            )
                        )
            used.setdefault(name, {})[map_name] = [chosen[i] for i in sorted(chosen)]
    return tasks, used


def scenario_document(
    records: list[RouteEpisode],
    settings: EvalSettings,
    spots: dict[str, dict[str, list[dict[str, Any]]]],
    policy: PolicySpec,
    checkpoint: dict[str, Any] | None = None,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """eval.json for scenario episodes: the protocol's document (its summary per map and density over
    all presets) plus `scenarios`: the spots and a row per preset, map and density with the event rate."""
    document = evaluation_document(
        records, settings, {name: [] for name in settings.maps}, policy, checkpoint, config
    )
    if not set(spots).isdisjoint(WALKER_SCENARIOS):  # a preset's own walkers: pedestrian hits are measured
        score = document["driving_score"]
        score["not_measured"] = [k for k in score["not_measured"] if k != "collisions_pedestrian"]
    rows = []
    for name in spots:
        for map_name in spots[name]:
            for density in settings.traffic:
                cell = [
                    r
                    for r in records
                    if isinstance(r, ScenarioEpisode)
                    and (r.scenario, r.map, r.traffic) == (name, map_name, density)
                ]
                if cell:
                    row = summary_row(list[RouteEpisode](cell), scenario=name, map=map_name, traffic=density)
                    rows.append(
                        row | {"event_rate": float(np.mean([bool(r.outcome.get("event")) for r in cell]))}
                    )
    document["scenarios"] = json_ready({"names": list(spots), "spots": spots, "summary": rows})
    return document
