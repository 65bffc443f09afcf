"""The evaluation protocol: a policy driven deterministically on a map's fixed routes at each density.

For every map, traffic density (empty 0, regular 20, dense 40 vehicles), seed and repeat, each of the
map's 10 test (or validation) routes is one episode of a fresh reset: world seed derived from (seed,
route, repeat), eval-mode env (the episode ends at the route's end, a collision, 90 s stalled or the
3,000 m budget), the policy acting until then. The evaluation itself also ends an episode that strays
farther than 30 m from its route (leaderboard 1.0's route deviation) or, if asked, runs past
`max_steps`. Episodes are independent, so `jobs` worker processes give the same records as one, in
the same order.

Traffic lights and walkers (`EvalSettings.traffic_lights`, `pedestrians`, as env.traffic_lights and
env.pedestrians): with lights on, each red light run is a `red_light` infraction (penalty 0.70; `obey`
also ends the episode), with walkers a pedestrian hit is `collisions_pedestrian` (0.50); eval.json's
`not_measured` lists what a setting left out, and each record counts its `red_lights_run`.

On CARLA (`world: carla`) every env connects to the server `EvalSettings.carla` names (host, its first
port and Traffic Manager port; CARLA's defaults when None), as a training env does with the run's config.
One CARLA server holds one world, so CARLA evaluation runs in one process: `jobs` > 1 is refused there.

Policies: the `autopilot` (the privileged reference driver), `random` (uniform actions from the
episode's seed) and a trained SB3 `checkpoint` acting with `predict(obs, deterministic=True)`.
`evaluation_document` turns the records into eval.json: records, per-route results, a summary per
map and density, and what produced them; nothing in it depends on the clock or the number of jobs.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import platform
import signal
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from vlmrl.config import MAX_PEDESTRIANS, TRAFFIC_LIGHT_MODES, CarlaConfig, EnvConfig
from vlmrl.core.errors import UserError
from vlmrl.core.state import Termination
from vlmrl.core.vocabulary import TRAFFIC_DENSITIES
from vlmrl.envs.eval_routes import SPLITS, routes_for
from vlmrl.maps import load_map, plan_route
from vlmrl.metrics import (
    INFRACTION_KINDS,
    INFRACTION_PENALTIES,
    LEADERBOARD_VERSION,
    OFF_ROUTE_LANES_M,
    ROUTE_DEVIATION,
    ROUTE_DEVIATION_M,
    ROUTE_ENDING_INFRACTIONS,
    SUCCESS_RADIUS_M,
    RouteEpisode,
    RouteEpisodeAccumulator,
    collisions_by_manner,
    route_termination_shares,
    summarize_routes,
)

DOCUMENT_FORMAT = "vlmrl-eval/1"
EVAL_FILE = "eval.json"
TIMING_FILE = "timing.json"
DENSITIES = tuple(TRAFFIC_DENSITIES)
POLICIES = ("autopilot", "random", "checkpoint")
# Leaderboard infractions the embedded simulator cannot produce (no stop signs), and those a setting leaves
# out: pedestrian hits without walkers, red lights with env.traffic_lights off.
NOT_MEASURED = ("stop_infraction",)
# What eval.json says the driving score was computed on, per world.
COMPUTED_ON = {
    "sim": "the vlmrl embedded simulator (not CARLA): comparable in form, not in value",
    "carla": "a CARLA server, with vlmrl's routes and infraction rules (not the CARLA leaderboard's scenarios)",
}
VERSIONED_PACKAGES = ("vlmrl", "numpy", "torch", "stable-baselines3", "gymnasium", "carla")


@dataclass(frozen=True)
class PolicySpec:
    """Which policy drives: a name, plus the model file and algorithm for a checkpoint (picklable)."""

    kind: str
    model_path: str | None = None
    algo: str | None = None
    action_repeat: int = 1  # the run's algo.action_repeat: world steps a checkpoint's action is held for

    def __post_init__(self) -> None:
        if self.kind not in POLICIES:
            raise UserError(f"unknown policy {self.kind!r}: use one of {', '.join(POLICIES[:2])}")
        if (self.kind == "checkpoint") != (self.model_path is not None):
            raise ValueError("a checkpoint policy needs model_path, and only it")


@dataclass(frozen=True)
class EpisodeTask:
    """One episode to run: where (map, density, route) and with which seeds."""

    map: str
    traffic: str
    seed: int
    route_index: int
    repeat: int
    start: int
    goal: int
    episode_seed: int
    route_length_m: float
    world: str = "sim"
    max_steps: int | None = None
    carla: CarlaConfig | None = None  # the server of a CARLA world (see EvalSettings)
    traffic_lights: str = "off"
    pedestrians: int = 0
    bev_coverage: bool = False  # env.bev_coverage of the policy's run
    scenario: str | None = None  # a scenario preset's episode (vlmrl.eval.scenarios): route_index = its spot

    def where(self) -> dict[str, Any]:
        """The fields of the task a RouteEpisode repeats."""
        return {
            "map": self.map,
            "traffic": self.traffic,
            "seed": self.seed,
            "route_index": self.route_index,
            "repeat": self.repeat,
            "start": self.start,
            "goal": self.goal,
            "episode_seed": self.episode_seed,
            "route_length_m": self.route_length_m,
        }


@dataclass(frozen=True)
class EvalSettings:
    """What to evaluate on: maps, densities, seeds, N episodes per route, the route split, the world; on
    CARLA, `carla` is the server every env connects to (its host, port_for(0) and tm_port_for(0))."""

    maps: tuple[str, ...]
    traffic: tuple[str, ...] = DENSITIES
    seeds: tuple[int, ...] = (0,)
    episodes_per_route: int = 1
    routes: str = "test"
    route_indices: tuple[int, ...] | None = None  # a subset of the split's routes (default: all)
    max_steps: int | None = None
    world: str = "sim"
    carla: CarlaConfig | None = None
    traffic_lights: str = "off"  # env.traffic_lights: off, observe or obey
    pedestrians: int = 0  # env.pedestrians
    bev_coverage: bool = False  # env.bev_coverage: the policy's observation, always its run's

    def check(self) -> None:
        """UserError for any value that cannot be evaluated (before any work is done)."""
        if not self.maps:
            raise UserError("no map to evaluate on: give at least one with --maps")
        if not self.traffic:
            raise UserError(f"no traffic density given: use some of {', '.join(DENSITIES)}")
        for density in self.traffic:
            if density not in DENSITIES:
                raise UserError(f"unknown traffic density {density!r}: use some of {', '.join(DENSITIES)}")
        if not self.seeds:
            raise UserError("no seed given: --seeds needs at least one")
        for seed in self.seeds:
            if seed < 0:
                raise UserError(f"seeds must be >= 0, got {seed}")
        if self.episodes_per_route < 1:
            raise UserError(f"--episodes-per-route must be at least 1, got {self.episodes_per_route}")
        if self.routes not in SPLITS:
            raise UserError(f"unknown route split {self.routes!r}: use one of {', '.join(SPLITS)}")
        if self.max_steps is not None and self.max_steps < 1:
            raise UserError(f"--max-steps must be at least 1, got {self.max_steps}")
        if self.traffic_lights not in TRAFFIC_LIGHT_MODES:
            raise UserError(
                f"unknown traffic_lights {self.traffic_lights!r}: use one of {', '.join(TRAFFIC_LIGHT_MODES)}"
            )
        if not 0 <= self.pedestrians <= MAX_PEDESTRIANS:
            raise UserError(f"pedestrians must be in 0..{MAX_PEDESTRIANS}, got {self.pedestrians}")
        lists = (("maps", self.maps), ("traffic", self.traffic), ("seeds", self.seeds))
        for name, values in (*lists, ("only-routes", self.route_indices or ())):
            if len(set(values)) != len(values):
                raise UserError(f"--{name} lists a value twice: {', '.join(map(str, values))}")

    def not_measured(self) -> list[str]:
        """The leaderboard infractions these settings cannot produce."""
        unmeasured = {
            "collisions_pedestrian": self.pedestrians == 0,
            "red_light": self.traffic_lights == "off",
            **dict.fromkeys(NOT_MEASURED, True),
        }
        return [kind for kind, left_out in unmeasured.items() if left_out]

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON-ready data (tuples as lists); `carla` only for a CARLA world, as its dict."""
        data = asdict(self)
        data.pop("carla")
        if self.world == "carla":
            data["carla"] = (self.carla or CarlaConfig()).model_dump(mode="json")
        return {key: list(value) if isinstance(value, tuple) else value for key, value in data.items()}


def run_observation(env: EnvConfig) -> dict[str, Any]:
    """The EvalSettings fields a run's env config fixes for its policy: lights, walkers and BEV drawing."""
    return {
        "traffic_lights": env.traffic_lights,
        "pedestrians": env.pedestrians,
        "bev_coverage": env.bev_coverage,
    }


def episode_seed(seed: int, route_index: int, repeat: int) -> int:
    """The world seed of one episode: a well-mixed function of (evaluation seed, route, repeat)."""
    return int(np.random.SeedSequence([seed, route_index, repeat]).generate_state(1)[0] & 0x7FFFFFFF)


def map_routes(settings: EvalSettings) -> dict[str, list[dict[str, Any]]]:
    """Per map, the routes evaluated: index, start, goal, length (UserError for an unknown map, too
    few spawn points or a route index out of range)."""
    chosen: dict[str, list[dict[str, Any]]] = {}
    for name in settings.maps:
        graph = load_map(name)
        routes = routes_for(graph, settings.routes)
        indices = settings.route_indices if settings.route_indices is not None else range(len(routes))
        for index in indices:
            if not 0 <= index < len(routes):
                raise UserError(
                    f"route index {index} out of range: map {name!r} has {settings.routes} routes "
                    f"0..{len(routes) - 1}"
                )
        chosen[name] = [
            {
                "index": int(index),
                "start": routes[index][0],
                "goal": routes[index][1],
                "length_m": float(plan_route(graph, *routes[index]).length_m),
            }
            for index in indices
        ]
    return chosen


def plan_tasks(settings: EvalSettings, routes: dict[str, list[dict[str, Any]]]) -> list[EpisodeTask]:
    """Every episode, in the order of the records: map, density, seed, repeat, route."""
    return [
        EpisodeTask(
            map=name,
            traffic=density,
            seed=seed,
            route_index=route["index"],
            repeat=repeat,
            start=route["start"],
            goal=route["goal"],
            episode_seed=episode_seed(seed, route["index"], repeat),
            route_length_m=route["length_m"],
            world=settings.world,
            max_steps=settings.max_steps,
            carla=settings.carla,
            traffic_lights=settings.traffic_lights,
            pedestrians=settings.pedestrians,
            bev_coverage=settings.bev_coverage,
        )
        for name in settings.maps
        for density in settings.traffic
        for seed in settings.seeds
        for repeat in range(settings.episodes_per_route)
        for route in routes[name]
    ]


def check_jobs(jobs: int, world: str) -> None:
    """UserError for more than one job on CARLA: each would need a server of its own, and one process
    drives a CARLA server as fast as it steps."""
    if jobs > 1 and world == "carla":
        raise UserError(f"--jobs {jobs}: CARLA evaluation runs in one process on one server; use --jobs 1")


def eval_env(
    map_name: str,
    traffic: str,
    world: str,
    carla: CarlaConfig | None,
    traffic_lights: str = "off",
    pedestrians: int = 0,
    bev_coverage: bool = False,
):
    """An eval-mode env on `map_name`: on CARLA connected to `carla`'s first server, as training's env 0;
    lights, walkers and BEV as env.traffic_lights, env.pedestrians and env.bev_coverage."""
    from vlmrl.worlds import make_env

    return make_env(
        map_name,
        traffic,
        world=world,
        traffic_lights=traffic_lights,
        pedestrians=pedestrians,
        bev_coverage=bev_coverage,
        eval_mode=True,
        seed=0,  # every episode's reset reseeds the world; 0 keeps construction the same everywhere
        success_radius_m=SUCCESS_RADIUS_M,
        world_kwargs={"carla": carla} if world == "carla" else None,
    )


def check_policy(policy: PolicySpec, settings: EvalSettings) -> Any:
    """A checkpoint's model, once it loaded and fits each map's env (UserError otherwise); None for the
    autopilot and random policies, which need no check."""
    if policy.kind != "checkpoint":
        return None
    from vlmrl.rl.checkpoints import check_spaces, load_policy_model

    model = load_policy_model(policy.model_path, policy.algo)
    for name in settings.maps:
        env = eval_env(
            name,
            "empty",
            settings.world,
            settings.carla,
            settings.traffic_lights,
            settings.pedestrians,
            settings.bev_coverage,
        )
        try:
            check_spaces(model, env, policy.model_path, f"the env on map {name!r}")
        finally:
            env.close()
    return model


class EpisodeRunner:
    """Runs episodes in this process: one env per (map, density) built on first use, and the policy
    (a checkpoint's model given, or loaded here)."""

    def __init__(self, policy: PolicySpec, model: Any = None) -> None:
        self.policy = policy
        self.envs: dict[tuple[str, str, str, str, int, bool, str | None], Any] = {}
        self.model = model
        self.torch_threads: int | None = None
        if policy.kind == "checkpoint":
            import torch

            from vlmrl.rl.checkpoints import load_policy_model

            self.torch_threads = torch.get_num_threads()
            torch.set_num_threads(1)  # the same arithmetic in every process, whatever `jobs` is
            if self.model is None:
                self.model = load_policy_model(policy.model_path, policy.algo)

    def env(self, task: EpisodeTask):
        """The env for a task's map, density, world, lights, walkers and BEV, built on first use."""
        key = (
            task.map,
            task.traffic,
            task.world,
            task.traffic_lights,
            task.pedestrians,
            task.bev_coverage,
            task.scenario,
        )
        if task.scenario is not None and key not in self.envs:
            from vlmrl.eval.scenarios import scenario_env

            self.envs[key] = scenario_env(task)
        if key not in self.envs:
            self.envs[key] = eval_env(
                task.map,
                task.traffic,
                task.world,
                task.carla,
                task.traffic_lights,
                task.pedestrians,
                task.bev_coverage,
            )
        return self.envs[key]

    def actor(self, task: EpisodeTask) -> Callable[[Any, Any], np.ndarray]:
        """A fresh policy for one episode: action = actor(env, obs)."""
        if self.policy.kind == "autopilot":
            from vlmrl.envs.autopilot import Autopilot

            pilot = Autopilot()
            return lambda env, obs: pilot(env)
        if self.policy.kind == "random":
            rng = np.random.default_rng(task.episode_seed)
            return lambda env, obs: rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        from vlmrl.rl.checkpoints import checkpoint_actor

        return checkpoint_actor(self.model, self.policy.action_repeat)

    def run(self, task: EpisodeTask, on_step: Callable[[Any, Any, dict], None] | None = None) -> RouteEpisode:
        """Drive one task's episode to its end; its record. `on_step(env, obs, info)` sees every step
        (a video of the episode, say); it must not change the env."""
        env = self.env(task)
        where = {"route": (task.start, task.goal)} if task.scenario is None else {"spot": task.route_index}
        obs, _ = env.reset(seed=task.episode_seed, options=where)
        act = self.actor(task)
        record = RouteEpisodeAccumulator()
        termination = None
        while termination is None:
            obs, _, terminated, truncated, info = env.step(act(env, obs))
            if on_step is not None:
                on_step(env, obs, info)
            state = info["state"]
            record.step(state, info.get("red_lights_run", 0), info.get("collision_manner"))
            if terminated or truncated:
                termination = info["termination"]
            elif abs(float(state.lateral_offset_m)) > ROUTE_DEVIATION_M:
                termination = ROUTE_DEVIATION
            elif task.max_steps is not None and record.steps >= task.max_steps:
                termination = Termination.TIME_LIMIT.name.lower()
        if task.scenario is not None:
            from vlmrl.eval.scenarios import scenario_record

            return scenario_record(record.finish(termination, **task.where()), env.outcome())
        return record.finish(termination, **task.where())

    def close(self) -> None:
        """Close every env and restore torch's thread count."""
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        if self.torch_threads is not None:
            import torch

            torch.set_num_threads(self.torch_threads)


_WORKER: EpisodeRunner | None = None


def _start_worker(policy: PolicySpec) -> None:
    global _WORKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    import cv2

    cv2.setNumThreads(1)
    _WORKER = EpisodeRunner(policy)


def _run_in_worker(item: tuple[int, EpisodeTask]) -> tuple[int, RouteEpisode]:
    index, task = item
    return index, _WORKER.run(task)


def run_tasks(
    tasks: list[EpisodeTask],
    policy: PolicySpec,
    jobs: int = 1,
    progress: bool = True,
    model: Any = None,
) -> list[RouteEpisode]:
    """The records of `tasks` in their order; `jobs` > 1 runs them in that many spawned processes
    (each loads the checkpoint itself; not on CARLA, see check_jobs), otherwise here (with `model`, if
    already loaded)."""
    from tqdm import tqdm

    for world in {task.world for task in tasks}:
        check_jobs(jobs, world)

    records: list[RouteEpisode | None] = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc="eval", unit="ep", file=sys.stderr, disable=not progress)
    done = successes = 0

    def finished(index: int, record: RouteEpisode) -> None:
        nonlocal done, successes
        records[index] = record
        done += 1
        successes += bool(record.success)
        bar.update(1)
        bar.set_postfix_str(f"SR {successes / done:.2f}", refresh=False)

    try:
        if jobs <= 1 or len(tasks) <= 1:
            runner = EpisodeRunner(policy, model)
            try:
                for index, task in enumerate(tasks):
                    finished(index, runner.run(task))
            finally:
                runner.close()
        else:
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(jobs, len(tasks)), _start_worker, (policy,)) as pool:
                for index, record in pool.imap_unordered(_run_in_worker, enumerate(tasks), chunksize=1):
                    finished(index, record)
    finally:
        bar.close()
    return records  # type: ignore[return-value]


def summary_row(records: list[RouteEpisode], **keys: Any) -> dict[str, Any]:
    """One row of eval.json's summaries: the `keys` that name the cell, its metrics, how its episodes
    ended and its vehicle collisions by manner."""
    return {
        **keys,
        **summarize_routes(records),
        "ended_by": route_termination_shares(records),
        "collisions_by_manner": collisions_by_manner(records),
    }


def evaluation_document(
    records: list[RouteEpisode],
    settings: EvalSettings,
    routes: dict[str, list[dict[str, Any]]],
    policy: PolicySpec,
    checkpoint: dict[str, Any] | None = None,
    config: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """eval.json's content: settings, routes, summary (map x density), per-route results, records."""
    summary, per_route = [], []
    for name in settings.maps:
        for density in settings.traffic:
            cell = [r for r in records if r.map == name and r.traffic == density]
            summary.append(summary_row(cell, map=name, traffic=density))
            for route in routes[name]:
                mine = [r for r in cell if r.route_index == route["index"]]
                per_route.append(
                    summary_row(
                        mine,
                        map=name,
                        traffic=density,
                        route_index=route["index"],
                        start=route["start"],
                        goal=route["goal"],
                        length_m=route["length_m"],
                    )
                )
    document = {
        "format": DOCUMENT_FORMAT,
        "policy": {"kind": policy.kind, "checkpoint": checkpoint},
        "settings": settings.to_dict()
        | {
            "success_radius_m": SUCCESS_RADIUS_M,
            "off_route_lanes_m": OFF_ROUTE_LANES_M,
            "route_deviation_m": ROUTE_DEVIATION_M,
        },
        "driving_score": {
            "computed_on": COMPUTED_ON[settings.world],
            "version": LEADERBOARD_VERSION,
            "coefficients": INFRACTION_PENALTIES,
            "ending_infractions": list(ROUTE_ENDING_INFRACTIONS),
            "infraction_kinds": list(INFRACTION_KINDS),
            "not_measured": settings.not_measured(),
        },
        "routes": routes,
        "summary": summary,
        "overall": summary_row(records),
        "per_route": per_route,
        "records": [r.to_dict() for r in records],
        "config": config,
        "versions": package_versions(),
    }
    return json_ready(document)


def timing_document(records: list[RouteEpisode], wall_s: float, jobs: int) -> dict[str, Any]:
    """timing.json's content: how long the episodes took (machine-dependent, so kept out of eval.json)."""
    steps = sum(r.steps for r in records)
    return {
        "wall_s": round(wall_s, 3),
        "episodes": len(records),
        "episodes_per_s": round(len(records) / wall_s, 4) if wall_s > 0 else None,
        "env_steps": steps,
        "env_steps_per_s": round(steps / wall_s, 1) if wall_s > 0 else None,
        "jobs": jobs,
    }


def write_evaluation(out: Path, document: dict[str, Any], timing: dict[str, Any]) -> None:
    """eval.json and timing.json into `out`, each replaced atomically, sorted keys for byte-stable files."""
    out.mkdir(parents=True, exist_ok=True)
    for name, content in ((EVAL_FILE, document), (TIMING_FILE, timing)):
        staging = out / f".{name}.tmp"
        staging.write_text(json.dumps(content, indent=1, sort_keys=True, allow_nan=False) + "\n")
        os.replace(staging, out / name)


def package_versions() -> dict[str, str | None]:
    """Versions of Python and the packages that decide the numbers, for eval.json."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def json_ready(value: Any) -> Any:
    """A copy with NaN/inf as None (strict JSON) and floats rounded to 6 decimals (stable, readable)."""
    if isinstance(value, dict):
        return {str(key): json_ready(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(item) for item in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float | np.floating):
        number = float(value)
        return round(number, 6) if math.isfinite(number) else None
    if isinstance(value, np.integer):
        return int(value)
    raise TypeError(f"not JSON-ready: {type(value).__name__}")
