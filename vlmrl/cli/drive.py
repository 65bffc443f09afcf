"""`vlmrl drive`: drive episodes with a trained checkpoint, the autopilot or random actions; print results,
record a video (how a user watches a policy drive). `--scenario NAME` drives a scenario preset's episodes
(vlmrl.scenarios) instead of the map's routes: on --map, else the preset's own town."""

from __future__ import annotations

import argparse
import json
import sys

from vlmrl.config import MAX_PEDESTRIANS, TRAFFIC_LIGHT_MODES
from vlmrl.core.errors import UserError
from vlmrl.core.vocabulary import TRAFFIC_DENSITIES
from vlmrl.scenarios import SCENARIO_NAMES, check_scenario_name

POLICIES = ("autopilot", "random")
ROUTE_SOURCES = ("eval", "random")
TRAFFIC = tuple(TRAFFIC_DENSITIES)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl drive`."""
    parser = subparsers.add_parser(
        "drive",
        help="drive episodes with a checkpoint, the autopilot or random actions (results, optional video)",
        description="Drive episodes on a map; each ends at its route's end (as in evaluation), so success is defined.",
    )
    parser.add_argument(
        "target",
        nargs="?",
        metavar="RUN_DIR|CHECKPOINT",
        help="drive a trained policy: a run folder or a .zip in one",
    )
    parser.add_argument(
        "--checkpoint", metavar="best|last|STEP", help="which checkpoint of the run (default best, else last)"
    )
    parser.add_argument(
        "--map",
        help="a shipped town name or an OpenDRIVE .xodr path (default: the run's map; required otherwise)",
    )
    parser.add_argument(
        "--policy",
        default=None,
        help=f"instead of a checkpoint: one of {', '.join(POLICIES)} (default autopilot)",
    )
    parser.add_argument(
        "--traffic",
        default=None,
        help=f"one of {', '.join(TRAFFIC)} (default regular; a scenario's own, empty, with --scenario)",
    )
    parser.add_argument(
        "--traffic-lights",
        metavar="MODE",
        help="env.traffic_lights: off, observe or obey (default: the run's; a scenario's own; else off)",
    )
    parser.add_argument(
        "--pedestrians",
        type=int,
        metavar="N",
        help="walkers on the sidewalks (default: the run's; a scenario's own; else 0)",
    )
    parser.add_argument(
        "--scenario",
        metavar="NAME",
        help="drive a scenario preset's episodes (seeded: same --seed, same episodes): "
        + ", ".join(SCENARIO_NAMES),
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the world, the routes and the random policy"
    )
    parser.add_argument(
        "--routes",
        default="eval",
        help="eval: the map's 10 evaluation routes; random: random spawn-point pairs",
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="number of episodes (default: 10 eval, 1 random or scenario)",
    )
    parser.add_argument(
        "--start", type=int, default=None, help="start spawn index (with --goal: drive that route)"
    )
    parser.add_argument("--goal", type=int, default=None, help="goal spawn index")
    parser.add_argument(
        "--video", default=None, metavar="OUT.mp4|OUT.gif", help="record BEV masks + RGB frame"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing --video file")
    parser.add_argument("--json", action="store_true", help="print one JSON object with episodes and summary")
    parser.set_defaults(func=run)


def check_args(args: argparse.Namespace) -> None:
    """One-line errors for names and numbers argparse cannot check by itself (the map is found, too)."""
    from vlmrl.maps.source import resolve_map

    if args.target is not None and args.policy is not None:
        raise UserError(
            f"give a run folder / checkpoint or --policy, not both ({args.target}, {args.policy})"
        )
    if args.checkpoint is not None and args.target is None:
        raise UserError("--checkpoint picks a checkpoint of a run: give the run folder too")
    if args.map is None and args.target is None and args.scenario is None:
        raise UserError(
            "no map: give --map (a shipped town or an .xodr path), or a run folder to drive its map"
        )
    if args.map is not None:
        resolve_map(args.map)
    if args.traffic_lights is not None and args.traffic_lights not in TRAFFIC_LIGHT_MODES:
        modes = ", ".join(TRAFFIC_LIGHT_MODES)
        raise UserError(f"unknown --traffic-lights {args.traffic_lights!r}: use one of {modes}")
    if args.pedestrians is not None and not 0 <= args.pedestrians <= MAX_PEDESTRIANS:
        raise UserError(f"--pedestrians must be in 0..{MAX_PEDESTRIANS}, got {args.pedestrians}")
    if args.scenario is not None:
        check_scenario_name(args.scenario)
        given = [
            flag for flag, value in (("--start", args.start), ("--goal", args.goal)) if value is not None
        ]
        if given or args.routes != "eval":
            raise UserError(
                f"--scenario drives the preset's own routes: drop {', '.join(given) or '--routes'}"
            )
    if args.policy is not None and args.policy not in POLICIES:
        raise UserError(f"unknown policy {args.policy!r}: use one of {', '.join(POLICIES)}")
    if args.traffic is not None and args.traffic not in TRAFFIC:
        raise UserError(f"unknown traffic density {args.traffic!r}: use one of {', '.join(TRAFFIC)}")
    if args.routes not in ROUTE_SOURCES:
        raise UserError(f"unknown route source {args.routes!r}: use one of {', '.join(ROUTE_SOURCES)}")
    if args.episodes is not None and args.episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {args.episodes}")
    if (args.start is None) != (args.goal is None):
        raise UserError("give --start and --goal together (two spawn indices), or neither")
    if args.start is not None and args.start == args.goal:
        raise UserError(f"--start and --goal are both spawn point {args.start}: give two different points")


def run(args: argparse.Namespace) -> int:
    """Drive the requested episodes; print (or --json) their results, write the video."""
    check_args(args)
    from vlmrl.envs.video import check_video_path

    checkpoint = None
    if args.target is not None:
        from vlmrl.rl.checkpoints import resolve_checkpoint

        checkpoint = resolve_checkpoint(args.target, args.checkpoint)
        if checkpoint.config.env.world != "sim":
            raise UserError(f"{args.target} was trained on a CARLA server: drive it with `vlmrl eval` there")
    video_path = check_video_path(args.video, args.force) if args.video else None

    import numpy as np

    from vlmrl.envs.driving_env import DrivingEnv
    from vlmrl.envs.video import VideoWriter
    from vlmrl.worlds import make_env

    lights, walkers = args.traffic_lights, args.pedestrians
    coverage = checkpoint is not None and checkpoint.config.env.bev_coverage  # the policy's BEV, always
    if checkpoint is not None:  # the observation the policy was trained with, unless asked otherwise
        lights = lights if lights is not None else checkpoint.config.env.traffic_lights
        walkers = walkers if walkers is not None else checkpoint.config.env.pedestrians
    env: DrivingEnv
    if args.scenario is not None:
        from vlmrl.scenarios.registry import make_scenario_env

        env = make_scenario_env(
            args.scenario,
            args.map,
            traffic=args.traffic,
            seed=args.seed,
            traffic_lights=lights,
            pedestrians=walkers,
            bev_coverage=coverage,
        )
    else:
        map_name = args.map if checkpoint is None else args.map or checkpoint.config.env.map
        env = make_env(
            map_name,
            args.traffic or "regular",
            eval_mode=True,
            seed=args.seed,
            routes=args.routes,
            traffic_lights=lights or "off",
            pedestrians=walkers or 0,
            bev_coverage=coverage,
        )
    if args.start is not None:
        env.check_spawn_index(args.start, "start")
        env.check_spawn_index(args.goal, "goal")
    actors = policy_actors(args.policy or "autopilot", checkpoint, env)
    n_episodes = args.episodes or (
        10 if args.routes == "eval" and args.start is None and args.scenario is None else 1
    )
    env.action_space.seed(args.seed)
    if video_path is None:
        episodes = _drive(env, args, actors, n_episodes, None)
    else:
        with VideoWriter(video_path, env.metadata["render_fps"]) as writer:
            episodes = _drive(env, args, actors, n_episodes, writer)
    env.close()
    summary = {
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "collision_rate": float(np.mean([e["collided"] for e in episodes])),
        "episodes": len(episodes),
        "map": env.graph.name,
        "traffic": traffic_name(env.n_vehicles),
        **({"scenario": args.scenario} if args.scenario is not None else {}),
        "policy": checkpoint.describe() if checkpoint is not None else (args.policy or "autopilot"),
    }
    if args.json:
        video = {"video": str(video_path)} if video_path else {}
        print(json.dumps({"episodes": episodes, "summary": summary, **video}))
    else:
        for i, e in enumerate(episodes):
            print(
                f"episode {i}: route {e['route'][0]}->{e['route'][1]}  {e['termination']:<10} "
                f"success={e['success']!s:<5} distance={e['distance_m']:.0f} m  time={e['time_s']:.0f} s"
                + (f"  collision={e['collision_kind']}" if e["collided"] else "")
                + (f"  {scenario_line(e['scenario'])}" if "scenario" in e else "")
            )
        print(f"success rate {summary['success_rate']:.2f}, collision rate {summary['collision_rate']:.2f}")
        if video_path:
            print(f"video: {video_path}")
    return 0


def _drive(env, args: argparse.Namespace, actors, n_episodes: int, writer) -> list[dict]:
    """Drive `n_episodes` episodes, each frame's panel into `writer` when given; one record per episode."""
    from tqdm import tqdm

    from vlmrl.core.state import CollisionKind
    from vlmrl.envs.video import episode_panel

    episodes = []
    bar = tqdm(range(n_episodes), desc="episodes", unit="ep", file=sys.stderr, disable=n_episodes < 2)
    for episode in bar:
        options = {"route": (args.start, args.goal)} if args.start is not None else None
        obs, info = env.reset(options=options)
        act = actors()
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(act(env, obs))
            done = terminated or truncated
            if writer is not None:
                writer.add(episode_panel(env, obs, info, f"ep {episode}"))
        state = info["state"]
        kind = CollisionKind(int(state.collision_kind))
        episodes.append(
            {
                "route": [None if i is None else int(i) for i in env.route_pair],
                "success": bool(state.success),
                "collided": bool(state.collided),
                "collision_kind": kind.name.lower() if kind != CollisionKind.NONE else None,
                "distance_m": round(float(state.distance_driven_m), 2),
                "routes_completed": round(float(state.routes_completed), 4),
                "termination": info["termination"],
                "time_s": round(float(env.snapshot.time_s), 2),
                **({"scenario": info["scenario"]} if "scenario" in info else {}),
            }
        )
    return episodes


def traffic_name(n_vehicles: int) -> str:
    """The density's name for a vehicle count (the count itself if it names none)."""
    names = [name for name, count in TRAFFIC_DENSITIES.items() if count == n_vehicles]
    return names[0] if names else str(n_vehicles)


def scenario_line(outcome: dict) -> str:
    """A scenario's outcome in a few words: whether its event happened, and its numbers."""
    numbers = " ".join(
        f"{key}={value:.1f}" if isinstance(value, float) else f"{key}={value}"
        for key, value in outcome.items()
        if key not in ("scenario", "released", "event") and value is not None
    )
    return f"{outcome['scenario']}: event={outcome['event']} {numbers}"


def policy_actors(policy: str, checkpoint, env):
    """A maker of one episode's actor, action = act(env, obs): the checkpoint's deterministic action (its
    spaces checked against the env, held for its algo.action_repeat steps), the autopilot's, or a uniform
    random one from the env's seeded action space."""
    if checkpoint is not None:
        from vlmrl.rl.checkpoints import check_spaces, checkpoint_actor, load_policy_model

        algo = checkpoint.config.algo
        model = load_policy_model(checkpoint.model_path, algo.name)
        check_spaces(model, env, checkpoint.model_path, "the drive env")
        return lambda: checkpoint_actor(model, algo.action_repeat)
    if policy == "autopilot":
        from vlmrl.envs.autopilot import Autopilot

        pilot = Autopilot()
        return lambda: lambda env, obs: pilot(env)
    return lambda: lambda env, obs: env.action_space.sample()
