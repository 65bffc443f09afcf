"""Learning per wall-clock minute: train for a time budget, validate on the way, test at the end.

The run trains `--config` until `--minutes` of wall-clock (or `--cpu-minutes` of process CPU) training
time are spent (validation time is left out of the budget), validates the policy on the map's
validation routes every `--eval-every-minutes`, keeps the best validated checkpoint, and finally drives
that checkpoint on the 10 test routes at the training density for each `--test-seeds` seed (and, with
`--test-scenarios NAME...`, SCENARIO_EPISODES episodes of each scenario preset on the map). The JSON
holds the validation curve (minutes, CPU minutes, env and gradient steps, SR/RC/CR), the test metrics,
the minutes to validation SR 0.5 / 0.8 / 0.9, and the machine's speed on two fixed micro-benchmarks
with the budget the same work would take on the development machine.

`--vs NAME` trains a second config under the same budget at the same time: each run in its own process
pinned to one core of those the command may use, so a `taskset` mask is kept (its learner, labeller and
env share that core; with one usable core the cpu profile leaves `train.collect_in_worker` off, since a
worker there would only share it), so both get the same machine. A single run uses both cores (with the
cpu profile the envs collect in a worker process beside the learner), so its minutes buy about twice a
`--vs` run's work. The run folders stay: an interrupted run continues with `vlmrl train --resume`.
`RESULT_FILE` in the `--run-dir` folder holds the machine figures and `reference_minutes` from the start on
(an interrupted run keeps them) and the whole JSON once the command ends.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from vlmrl.core.machine import usable_cpu_ids
from vlmrl.core.vocabulary import density_list

SR_THRESHOLDS = (0.5, 0.8, 0.9)
# The SAC micro-benchmark on the development machine (2 cores, quiet, `vlmrl bench sim` on Town02 at
# 1,294 env steps/s; three runs gave 8.81, 8.61 and 8.80 updates/s). The update is the bottleneck of
# CPU training, so `reference_minutes` scales the budget by this machine's update rate against it.
REFERENCE_UPDATES_PER_S = 8.7
RESULT_FILE = "bench_learn.json"
SCENARIO_EPISODES = 30  # per --test-scenarios preset: evaluation seeds 0..29, each at the spot its seed draws
SCENARIO_EVAL_DIR = "eval_scenarios"  # in each run folder: the scenario episodes' eval.json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `vlmrl bench learn` (config, budget, comparison, evaluation cadence)."""
    parser.add_argument(
        "--config", default="vlm_rl", help="shipped config name or YAML file (default vlm_rl)"
    )
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument("--minutes", type=float, help="wall-clock training budget per run")
    budget.add_argument("--cpu-minutes", type=float, help="process CPU-time training budget per run")
    parser.add_argument("--vs", metavar="CONFIG", help="a second config trained side by side, same budget")
    parser.add_argument(
        "--vs-set",
        dest="vs_sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="overrides for the --vs run only (compare two learner settings of one config)",
    )
    parser.add_argument(
        "--eval-every-minutes", type=float, help="minutes of training between validations (default budget/6)"
    )
    parser.add_argument("--map", help="train and evaluate on this map instead of the config's")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--seed", type=int, help="training seed (default: the config's)")
    parser.add_argument(
        "--test-seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation seeds (default 0 1 2)"
    )
    parser.add_argument(
        "--test-scenarios",
        nargs="+",
        default=[],
        metavar="NAME",
        help=f"also drive the best checkpoint on these scenario presets ({SCENARIO_EPISODES} episodes each, "
        "the preset's own traffic, on --map)",
    )
    parser.add_argument(
        "--test-scenario-traffic",
        nargs="+",
        default=[],
        metavar="DENSITY",
        help="drive the --test-scenarios presets in these densities (empty, regular, dense; comma- or "
        "space-separated) instead of their own",
    )
    parser.add_argument(
        "--run-dir", type=Path, help="folder for the run folders (default runs/bench-learn-TIME)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Train, validate and test one config (or two side by side); the JSON result."""
    from vlmrl.core.errors import UserError
    from vlmrl.core.files import check_output_dir

    budget = args.minutes if args.minutes is not None else args.cpu_minutes
    if budget is None or not 0 < budget < math.inf:
        raise UserError(f"the budget must be a positive, finite number of minutes, got {budget}")
    every = args.eval_every_minutes if args.eval_every_minutes is not None else budget / 6.0
    if not 0 < every <= budget:
        raise UserError(
            f"--eval-every-minutes {every:g} does not fit the {budget:g}-minute budget: "
            "the budget is too short to evaluate; raise the budget or lower the interval"
        )
    if any(s < 0 for s in args.test_seeds):
        raise UserError(f"--test-seeds must be >= 0, got {args.test_seeds}")
    if args.test_scenarios:
        from vlmrl.scenarios import scenario_names

        args.test_scenarios = list(scenario_names(args.test_scenarios))
    if args.test_scenario_traffic and not args.test_scenarios:
        raise UserError("--test-scenario-traffic sets the density of --test-scenarios: name the presets too")
    if args.test_scenario_traffic:
        args.test_scenario_traffic = list(density_list(args.test_scenario_traffic, "--test-scenario-traffic"))
    root = args.run_dir or Path("runs") / time.strftime("bench-learn-%Y%m%d-%H%M%S")
    check_output_dir(root, "--run-dir", writes=(RESULT_FILE,))
    names = [args.config] if args.vs is None else [args.config, args.vs]
    if args.vs_sets and args.vs is None:
        raise UserError("--vs-set changes the --vs run: name it with --vs CONFIG")
    jobs = [_job(args, name, root, every, index) for index, name in enumerate(names)]
    for job in jobs:
        _check(job)  # every input, both configs, before any training starts
    from vlmrl.experiment.runfiles import write_json

    result: dict[str, Any] = {"machine_speed": machine_speed(), "budget": _budget(args, every)}
    result["reference_minutes"] = reference_minutes(budget, result["budget"]["kind"], result["machine_speed"])
    write_json(root / RESULT_FILE, result)
    if len(jobs) == 1:
        result["runs"] = [learn(jobs[0])]
    else:
        result["sharing"] = "each run in its own process pinned to one core"
        with ProcessPoolExecutor(len(jobs), mp_context=get_context("spawn")) as pool:
            result["runs"] = list(pool.map(learn, jobs))
    write_json(root / RESULT_FILE, result)
    return result


def reference_minutes(budget: float, kind: str, speed: dict[str, float]) -> float:
    """The development machine's minutes that do this budget's learning: scaled by the SAC update rate per
    CPU-second for a CPU budget (what the run gets on a shared machine), per wall second for a wall one."""
    rate = speed["sac_updates_per_cpu_second"] if kind == "cpu" else speed["sac_updates_per_second"]
    return round(budget * rate / REFERENCE_UPDATES_PER_S, 2)


def _budget(args: argparse.Namespace, every: float) -> dict[str, Any]:
    kind = "wall" if args.minutes is not None else "cpu"
    return {"kind": kind, "minutes": args.minutes or args.cpu_minutes, "eval_every_minutes": every}


def _job(args: argparse.Namespace, name: str, root: Path, every: float, index: int) -> dict[str, Any]:
    """What one learning run needs, as plain data (it may go to another process)."""
    sets = list(args.sets) + (list(args.vs_sets) if index == 1 else [])
    if args.map:
        sets.append(f"env.map={args.map}")
    sets += [
        f"train.validate_every_minutes={every}",
        "train.validate_every=0",
        f"train.budget_minutes={args.minutes}" if args.minutes is not None else "train.budget_minutes=null",
        f"train.budget_cpu_minutes={args.cpu_minutes}"
        if args.cpu_minutes is not None
        else "train.budget_cpu_minutes=null",
    ]
    return {
        "config": name,
        "sets": sets,
        "seed": args.seed,
        "run_dir": str(root / f"{index}-{Path(name).stem}"),
        "test_seeds": list(args.test_seeds),
        "test_scenarios": list(args.test_scenarios),
        "test_scenario_traffic": list(args.test_scenario_traffic),  # empty: each preset's own
        "pin_core": None if args.vs is None else _vs_core(index),
        "progress": not args.no_progress,
    }


def _vs_core(index: int) -> int:
    """The core a `--vs` run is pinned to: the index-th of the cores this process may use (both runs share
    the one core of a one-core mask)."""
    cores = usable_cpu_ids()
    return cores[index % len(cores)]


def _check(job: dict[str, Any]):
    """(config, validator) of a job, or a UserError: unknown config, bad override, map too small, a map
    that cannot host a --test-scenarios preset, scenarios for a CARLA run."""
    from vlmrl.core.errors import UserError
    from vlmrl.eval.validation import validator
    from vlmrl.rl.training import UNTIL_BUDGET_STEPS, check_run_dir, resolve_config

    config = resolve_config(job["config"], job["sets"], None, UNTIL_BUDGET_STEPS, job["seed"], None)
    check_run_dir(Path(job["run_dir"]), resume=False)
    if job["test_scenarios"]:
        if config.env.world != "sim":
            raise UserError("--test-scenarios runs on the embedded simulator only: drop it for a CARLA run")
        _scenario_tasks(job, config)
    return config, validator(config)


def _scenario_settings(job: dict[str, Any], config):
    """EvalSettings of the scenario test: the run's map, the --test-scenario-traffic densities (else the
    presets' own), SCENARIO_EPISODES seeds, the run's lights, walkers and BEV."""
    from vlmrl.eval.protocol import EvalSettings, run_observation
    from vlmrl.eval.scenarios import preset_maps_and_traffic

    return EvalSettings(
        maps=(config.env.map,),
        traffic=tuple(job["test_scenario_traffic"])
        or preset_maps_and_traffic(tuple(job["test_scenarios"]))[1],
        seeds=tuple(range(SCENARIO_EPISODES)),
        **run_observation(config.env),
    )


def _scenario_tasks(job: dict[str, Any], config):
    """(settings, tasks, spots) of the scenario test; UserError for a map that cannot host a preset."""
    from vlmrl.eval.scenarios import plan_scenario_tasks

    settings = _scenario_settings(job, config)
    settings.check()  # an unknown or repeated density
    given = bool(job["test_scenario_traffic"])
    return (settings, *plan_scenario_tasks(tuple(job["test_scenarios"]), settings, traffic_given=given))


def _test_on_scenarios(job: dict[str, Any], config, checkpoint, policy) -> list[dict[str, Any]]:
    """Drive the checkpoint on the --test-scenarios presets; eval.json into SCENARIO_EVAL_DIR, and per
    preset its metrics, event rate and vehicle collisions by manner."""
    from vlmrl.eval import protocol
    from vlmrl.eval.scenarios import scenario_document

    settings, tasks, spots = _scenario_tasks(job, config)
    started = time.perf_counter()
    records = protocol.run_tasks(tasks, policy, jobs=1, progress=job["progress"])
    wall_s = time.perf_counter() - started
    document = scenario_document(
        records,
        settings,
        spots,
        policy,
        checkpoint.describe(),
        config.model_dump(mode="json"),
    )
    protocol.write_evaluation(
        Path(job["run_dir"]) / SCENARIO_EVAL_DIR, document, protocol.timing_document(records, wall_s, jobs=1)
    )
    keys = ("scenario", "traffic", "episodes", "SR", "CR", "CS", "AS", "event_rate")
    return [
        {k: row[k] for k in keys} | {"collisions_by_manner": _happened(row["collisions_by_manner"])}
        for row in document["scenarios"]["summary"]
    ]


def _happened(manners: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    """The manners of `collisions_by_manner` that at least one collision had (a short JSON)."""
    return {manner: counts for manner, counts in manners.items() if counts["collisions"]}


def learn(job: dict[str, Any]) -> dict[str, Any]:
    """Train one config for its budget, then test its best checkpoint; the run's part of the JSON."""
    if job["pin_core"] is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {job["pin_core"]})
    from vlmrl.eval import protocol
    from vlmrl.eval.protocol import EvalSettings, PolicySpec, run_observation
    from vlmrl.metrics import collisions_by_manner, summarize_routes
    from vlmrl.rl.checkpoints import resolve_checkpoint
    from vlmrl.rl.training import VALIDATION_FILE, Trainer

    config, validate = _check(job)
    run_dir = Path(job["run_dir"])
    summary = Trainer(config, run_dir, show_progress=job["progress"], validator=validate).run()
    curve = _curve(run_dir / VALIDATION_FILE)
    checkpoint = resolve_checkpoint(run_dir)
    settings = EvalSettings(
        maps=(config.env.map,),
        traffic=(config.env.traffic,),
        seeds=tuple(job["test_seeds"]),
        world=config.env.world,
        carla=config.carla if config.env.world == "carla" else None,
        **run_observation(config.env),
    )
    settings.check()
    routes = protocol.map_routes(settings)
    policy = PolicySpec("checkpoint", str(checkpoint.model_path), config.algo.name, config.algo.action_repeat)
    started = time.perf_counter()
    records = protocol.run_tasks(
        protocol.plan_tasks(settings, routes), policy, jobs=1, progress=job["progress"]
    )
    wall_s = time.perf_counter() - started
    protocol.write_evaluation(  # where `vlmrl eval RUN_DIR` writes it, so that `vlmrl report` finds it
        run_dir / "eval",
        protocol.evaluation_document(
            records, settings, routes, policy, checkpoint.describe(), config.model_dump(mode="json")
        ),
        protocol.timing_document(records, wall_s, jobs=1),
    )
    test = summarize_routes(records)
    scenarios = _test_on_scenarios(job, config, checkpoint, policy) if job["test_scenarios"] else None
    return {
        "config": config.name,
        "overrides": job["sets"],
        "run_dir": str(run_dir),
        "env_steps": summary.steps,
        "gradient_steps": summary.gradient_updates,
        "env_steps_per_wall_second": round(summary.env_steps_per_second, 2),  # validation included
        "interrupted": summary.interrupted,
        "curve": curve,
        "minutes_to_validation_sr": {
            str(t): next((p["minutes"] for p in curve if p["SR"] >= t), None) for t in SR_THRESHOLDS
        },
        "tested_checkpoint": checkpoint.which,
        "test": {k: test[k] for k in ("episodes", "SR", "RC", "CR", "CS", "AS", "DS")}
        | {"collisions_by_manner": _happened(collisions_by_manner(records))},
        "test_scenarios": scenarios,  # None without --test-scenarios
    }


def _curve(path: Path) -> list[dict[str, float]]:
    """validation.csv as a list of points (NaN where a run resumed from an older version left a cell empty)."""
    from vlmrl.report.runs import read_csv_columns

    columns = read_csv_columns(path) if path.is_file() else None
    if columns is None:
        return []
    return [
        dict(zip(columns, map(float, values), strict=True)) for values in zip(*columns.values(), strict=True)
    ]


def machine_speed() -> dict[str, float]:
    """Two fixed micro-benchmarks: DrivingEnv steps/s (grid_small, 20 cars, the autopilot, 600 steps)
    and CPU-profile SAC gradient steps per wall second and per CPU-second of the measuring thread (the
    default network, batch 64, 12 steps, one thread); on a shared machine the second falls much less."""
    import torch

    from vlmrl.envs.autopilot import Autopilot
    from vlmrl.worlds import make_env

    env = make_env("grid_small", "regular", seed=0)
    env.reset(seed=0)
    pilot = Autopilot()
    started = time.perf_counter()
    for _ in range(600):
        _, _, terminated, truncated, _ = env.step(pilot(env))
        if terminated or truncated:
            env.reset()
    env_rate = 600 / (time.perf_counter() - started)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        per_wall_s, per_cpu_s = _update_rates(env)
    finally:
        torch.set_num_threads(threads)
        env.close()
    return {
        "env_steps_per_second": round(env_rate, 1),
        "sac_updates_per_second": round(per_wall_s, 2),
        "sac_updates_per_cpu_second": round(per_cpu_s, 2),
    }


def _update_rates(env) -> tuple[float, float]:
    """Gradient steps per wall second and per CPU-second of this thread, of the default config's SAC (CPU
    profile) on a buffer of real observations."""
    from stable_baselines3 import SAC

    from vlmrl.rl.algorithms import policy_kwargs
    from vlmrl.rl.training import resolve_config

    config = resolve_config("vlm_rl", [], "cpu", 1, 0, None)
    model = SAC(
        "MultiInputPolicy",
        env,
        policy_kwargs=policy_kwargs(config),
        buffer_size=512,
        learning_starts=1_000,  # learn() below only fills the buffer
        batch_size=64,
        use_sde=config.algo.sac.use_sde,
        seed=0,
        device="cpu",
    )
    model.learn(200)
    model.train(gradient_steps=2, batch_size=64)  # warm-up
    started, started_cpu = time.perf_counter(), time.thread_time()
    model.train(gradient_steps=12, batch_size=64)
    return 12 / (time.perf_counter() - started), 12 / (time.thread_time() - started_cpu)
