"""Checkpoint selection without the test set: a training run's checkpoints scored on validation routes.

`validator(config)` is the hook `vlmrl train` hands to the Trainer: it drives a checkpoint's policy
deterministically on the first `train.validation_routes` validation routes of the training map (spawn
pairs disjoint from the 10 test routes) at the training density, lights and walkers, one episode per
route for each of `train.validation_seeds`. On CARLA it connects to the server slot after the training
envs' (`vlmrl.worlds.validation_carla`), never to a server a training env is ticking.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlmrl.config import ExperimentConfig
from vlmrl.eval.protocol import EvalSettings, PolicySpec, map_routes, plan_tasks, run_observation, run_tasks
from vlmrl.metrics import summarize_routes
from vlmrl.rl.training import Validator
from vlmrl.worlds import validation_carla


def validation_settings(config: ExperimentConfig) -> EvalSettings:
    """The validation episodes of a run: its map and density, its validation seeds, the first N validation
    routes; on CARLA on the validation server (port slot train.n_envs)."""
    world = config.env.world
    settings = EvalSettings(
        maps=(config.env.map,),
        traffic=(config.env.traffic,),
        seeds=tuple(config.train.validation_seeds),
        routes="validation",
        route_indices=tuple(range(config.train.validation_routes)),
        world=world,
        carla=validation_carla(config.carla, config.train.n_envs) if world == "carla" else None,
        **run_observation(config.env),
    )
    settings.check()
    return settings


def validator(config: ExperimentConfig) -> Validator:
    """validate(model, checkpoint) -> the summary (SR, RC, CR, ...) of its validation episodes."""
    settings = validation_settings(config)
    tasks = plan_tasks(settings, map_routes(settings))  # checked now: a map too small fails before training

    def validate(model: Any, checkpoint: Path) -> dict[str, float]:
        policy = PolicySpec("checkpoint", str(checkpoint), config.algo.name, config.algo.action_repeat)
        return summarize_routes(run_tasks(tasks, policy, jobs=1, progress=False, model=model))

    return validate
