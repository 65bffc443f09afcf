"""`vlmrl eval`: a trained checkpoint, the autopilot or random actions on the maps' fixed routes.

Writes eval.json (records, per-route results, the summary per map and density, the checkpoint's sha256,
the config and package versions; byte-identical for the same checkpoint, settings and seeds) and
timing.json (wall time, jobs) next to it, and prints a table. `--scenarios NAME...|all` drives scenario
presets' episodes instead of the routes (vlmrl.eval.scenarios): on --maps, else each preset's own town,
at --traffic, else each preset's own density; eval.json's `scenarios` holds a row per preset.
`--video-failures DIR` then drives every failed episode again and writes its video there (vlmrl.eval.videos).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from vlmrl.core.errors import UserError
from vlmrl.core.files import check_output_dir
from vlmrl.core.vocabulary import TRAFFIC_DENSITIES, density_list
from vlmrl.scenarios import ALL, SCENARIO_NAMES, scenario_names

POLICIES = ("autopilot", "random")
DENSITIES = tuple(TRAFFIC_DENSITIES)
ROUTE_SPLITS = ("test", "validation")
DEFAULT_MAP = "grid_small"
COLUMNS = (  # (summary key, header, format)
    ("episodes", "ep", "{:>4d}"),
    ("SR", "SR", "{:>5.2f}"),
    ("RC", "RC", "{:>5.2f}"),
    ("CR", "CR", "{:>5.2f}"),
    ("CS", "CS", "{:>6.2f}"),
    ("AS", "AS", "{:>6.1f}"),
    ("TD", "TD", "{:>7.0f}"),
    ("DS", "DS", "{:>5.2f}"),
    ("IP", "IP", "{:>5.2f}"),
    ("strict_success_rate", "strict", "{:>6.2f}"),
)
EVENT_COLUMN = ("event_rate", "event", "{:>5.2f}")  # scenario rows: share of episodes whose event happened
COUNT_COLUMNS = (  # (infraction kind, header, format): counts shown where the settings measure them
    ("red_light", "red", "{:>4d}"),
    ("collisions_pedestrian", "ped", "{:>4d}"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl eval`."""
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a checkpoint (or the autopilot / random actions) on the maps' fixed routes",
        description="Drive a map's 10 test (or validation) routes at each traffic density, over seeds; "
        "writes eval.json and timing.json into --out and prints SR, RC, CR, CS, AS, TD and a "
        "leaderboard-style driving score (on the embedded simulator, or on CARLA for a run trained there: "
        "the run's carla.host and first server port).",
    )
    parser.add_argument(
        "target", nargs="?", metavar="RUN_DIR|CHECKPOINT", help="a run folder or a checkpoint .zip in one"
    )
    parser.add_argument(
        "--checkpoint", metavar="best|last|STEP", help="which checkpoint of the run (default best, else last)"
    )
    parser.add_argument("--policy", help=f"instead of a checkpoint: one of {', '.join(POLICIES)}")
    parser.add_argument(
        "--maps",
        nargs="+",
        metavar="MAP",
        help="towns or .xodr files (default: the run's map, or grid_small; with --scenarios each preset's own)",
    )
    parser.add_argument(
        "--traffic",
        nargs="+",
        default=None,
        metavar="DENSITY",
        help="densities, comma- or space-separated (default: empty,regular,dense; with --scenarios each "
        "preset's own)",
    )
    parser.add_argument(
        "--scenarios",
        nargs="+",
        metavar="NAME",
        help=f"drive scenario presets instead of the routes: {', '.join(SCENARIO_NAMES)} or {ALL}",
    )
    parser.add_argument(
        "--traffic-lights",
        metavar="MODE",
        help="env.traffic_lights: off, observe or obey (default: the run's, else off; a checkpoint needs "
        "its own observation: off and observe/obey differ by the stop-line channel)",
    )
    parser.add_argument(
        "--pedestrians", type=int, metavar="N", help="walkers on the sidewalks (default: the run's, else 0)"
    )
    parser.add_argument("--episodes-per-route", type=int, default=1, metavar="N", help="per seed (default 1)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], metavar="S", help="seeds (default 0)")
    parser.add_argument("--jobs", type=int, default=1, metavar="J", help="worker processes (default 1)")
    parser.add_argument("--routes", default="test", help="test (default) or validation routes")
    parser.add_argument(
        "--only-routes", nargs="+", type=int, metavar="I", help="evaluate only these route indices (0..9)"
    )
    parser.add_argument("--max-steps", type=int, metavar="N", help="end an episode after N steps")
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="output folder (default RUN_DIR/eval for a run folder)"
    )
    parser.add_argument(
        "--video-failures",
        type=Path,
        metavar="DIR",
        help="afterwards, drive each failed episode again and write its MP4 (BEV | VLM frame) into DIR",
    )
    parser.add_argument(
        "--force", action="store_true", help="overwrite an existing eval.json in --out (and videos in DIR)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def check_args(args: argparse.Namespace) -> None:
    """One-line errors for what argparse cannot check by itself."""
    if args.policy is not None and args.policy not in POLICIES:
        raise UserError(f"unknown policy {args.policy!r}: use one of {', '.join(POLICIES)}")
    if args.policy is not None and args.target is not None:
        raise UserError(
            f"give a run folder / checkpoint or --policy, not both ({args.target}, {args.policy})"
        )
    if args.policy is None and args.target is None:
        raise UserError("nothing to evaluate: give a run folder or checkpoint, or --policy autopilot|random")
    if args.checkpoint is not None and args.target is None:
        raise UserError("--checkpoint picks a checkpoint of a run: give the run folder too")
    if args.routes not in ROUTE_SPLITS:
        raise UserError(f"unknown route split {args.routes!r}: use one of {', '.join(ROUTE_SPLITS)}")
    if args.jobs < 1:
        raise UserError(f"--jobs must be at least 1, got {args.jobs}")
    if args.scenarios is not None:
        scenario_names(args.scenarios)
        if args.routes != "test" or args.only_routes is not None:
            raise UserError("--scenarios drives the presets' own routes: drop --routes / --only-routes")
    if (
        args.video_failures is not None
        and args.out is not None
        and args.video_failures.resolve() == args.out.resolve()
    ):
        raise UserError(
            f"--video-failures {args.video_failures} is the --out folder: give the videos a folder of their own"
        )


def run(args: argparse.Namespace) -> int:
    """Check every input, run the episodes, print the table and write eval.json."""
    check_args(args)
    from vlmrl.eval.protocol import EVAL_FILE, TIMING_FILE, EvalSettings, PolicySpec, check_jobs

    scenarios = scenario_names(args.scenarios) if args.scenarios is not None else None
    traffic = density_list(args.traffic, "--traffic") if args.traffic is not None else DENSITIES

    checkpoint = None
    if args.target is not None:
        from vlmrl.rl.checkpoints import resolve_checkpoint

        checkpoint = resolve_checkpoint(args.target, args.checkpoint)
        algo = checkpoint.config.algo
        policy = PolicySpec("checkpoint", str(checkpoint.model_path), algo.name, algo.action_repeat)
        maps = tuple(args.maps or [checkpoint.config.env.map])
        world = checkpoint.config.env.world
        if scenarios is not None and world != "sim":
            raise UserError(
                f"{args.target} was trained on CARLA: scenarios run on the embedded simulator only"
            )
        carla = checkpoint.config.carla if world == "carla" else None  # the run's host and first server
        lights, walkers = checkpoint.config.env.traffic_lights, checkpoint.config.env.pedestrians
        coverage = checkpoint.config.env.bev_coverage
    else:
        policy = PolicySpec(args.policy)
        maps = tuple(args.maps or [DEFAULT_MAP])
        world, carla = "sim", None
        lights, walkers, coverage = "off", 0, False
    if scenarios is not None:
        from vlmrl.eval.scenarios import preset_maps_and_traffic

        own_maps, own_traffic = preset_maps_and_traffic(scenarios)
        maps = tuple(args.maps) if args.maps else own_maps
        traffic = traffic if args.traffic is not None else own_traffic
    settings = EvalSettings(
        maps=maps,
        traffic=traffic,
        seeds=tuple(args.seeds),
        episodes_per_route=args.episodes_per_route,
        routes=args.routes,
        route_indices=tuple(args.only_routes) if args.only_routes is not None else None,
        max_steps=args.max_steps,
        world=world,
        carla=carla,
        traffic_lights=args.traffic_lights if args.traffic_lights is not None else lights,
        pedestrians=args.pedestrians if args.pedestrians is not None else walkers,
        bev_coverage=coverage,
    )
    settings.check()
    check_jobs(args.jobs, world)
    if args.out is None:
        if checkpoint is None or not Path(args.target).is_dir():
            raise UserError("--out is required unless the target is a run folder (default RUN_DIR/eval)")
        args.out = checkpoint.run_dir / "eval"
    out = args.out
    check_output_dir(out, "--out", writes=(EVAL_FILE, TIMING_FILE), force=args.force)

    from vlmrl.eval.protocol import (
        check_policy,
        evaluation_document,
        map_routes,
        plan_tasks,
        run_tasks,
        timing_document,
        write_evaluation,
    )
    from vlmrl.worlds import check_world

    check_world(world, carla)
    if scenarios is None:
        routes = map_routes(settings)
        tasks = plan_tasks(settings, routes)
    else:
        from vlmrl.eval.scenarios import plan_scenario_tasks

        tasks, spots = plan_scenario_tasks(scenarios, settings, traffic_given=args.traffic is not None)
    if args.video_failures is not None:
        if world != "sim":
            raise UserError(
                "--video-failures records on the embedded simulator only; drop it for a CARLA run"
            )
        from vlmrl.eval.videos import video_name

        check_output_dir(
            args.video_failures, "--video-failures", writes={video_name(t) for t in tasks}, force=args.force
        )
    model = check_policy(policy, settings)
    if checkpoint is not None:
        print(f"vlmrl eval: {checkpoint.which} checkpoint {checkpoint.model_path}", file=sys.stderr)
    started = time.perf_counter()
    records = run_tasks(tasks, policy, jobs=args.jobs, progress=not args.no_progress, model=model)
    wall_s = time.perf_counter() - started
    described = checkpoint.describe() if checkpoint is not None else None
    config = checkpoint.config.model_dump(mode="json") if checkpoint is not None else None
    if scenarios is None:
        document = evaluation_document(records, settings, routes, policy, described, config)
    else:
        from vlmrl.eval.scenarios import scenario_document

        document = scenario_document(records, settings, spots, policy, described, config)
    timing = timing_document(records, wall_s, args.jobs)
    write_evaluation(out, document, timing)
    videos = None
    if args.video_failures is not None:
        from vlmrl.eval.videos import record_failures

        videos = record_failures(tasks, records, policy, args.video_failures, model, not args.no_progress)
    if args.json:
        shown = {"failure_videos": videos} if videos is not None else {}
        print(json.dumps({"eval_json": str(out / EVAL_FILE), **pick(document), "timing": timing, **shown}))
    else:
        not_measured = document["driving_score"]["not_measured"]
        counted = tuple(kind for kind, _, _ in COUNT_COLUMNS if kind not in not_measured)
        if scenarios is not None:
            print_table(document["scenarios"]["summary"], document["overall"], ("scenario", "map"), counted)
        else:
            print_table(document["summary"], document["overall"], counted=counted)
        print_manners(document["overall"]["collisions_by_manner"])
        print(
            f"{timing['episodes']} episodes in {wall_s:.1f} s ({timing['episodes_per_s']} episodes/s, "
            f"{args.jobs} job(s)); DS: leaderboard-1.0-style driving score on "
            + ("CARLA" if world == "carla" else "the embedded simulator")
        )
        print(f"wrote {out / EVAL_FILE}")
        if videos is not None:
            print_videos(videos, args.video_failures)
    return 0


def print_manners(manners: dict[str, dict[str, int]]) -> None:
    """One line: the vehicle collisions by manner, with how many hit a standing car (none: no line)."""
    parts = [
        f"{manner} {n['collisions']}"
        + (f" (the other car standing: {n['partner_standing']})" if n["partner_standing"] else "")
        for manner, n in manners.items()
        if n["collisions"]
    ]
    if parts:
        print("vehicle collisions by manner: " + ", ".join(parts))


def print_videos(videos: list[dict], folder: Path) -> None:
    """One line per failure video, flagging a replay that did not repeat its evaluated episode."""
    print(f"{len(videos)} failed episode(s) recorded in {folder}")
    for video in videos:
        flag = "" if video["same_as_evaluated"] else "  (the replay differed from the evaluated episode)"
        standing = ", the other car standing" if video["collision_partner_standing"] else ""
        manner = f" ({video['collision_manner']}{standing})" if video["collision_manner"] else ""
        print(f"  {video['video']}  {video['termination']}{manner}{flag}")


def pick(document: dict) -> dict:
    """The parts of eval.json that --json prints (with scenarios, their summary too)."""
    picked = {"summary": document["summary"], "overall": document["overall"]}
    if "scenarios" in document:
        picked["scenarios"] = document["scenarios"]["summary"]
    return picked


def print_table(
    summary: list[dict], overall: dict, first: tuple[str, ...] = ("map",), counted: tuple[str, ...] = ()
) -> None:
    """The summary as a fixed-width table, one row per map (or the `first` keys: scenario and map) and
    density; scenario rows add their event rate, and the `counted` infraction kinds their counts."""
    rows = [(" ".join(str(row[key]) for key in first), row["traffic"], row) for row in summary]
    if len(summary) > 1:
        rows.append(("all", "", overall))
    columns: tuple[tuple[str, str, str], ...] = COLUMNS + (EVENT_COLUMN,) if "scenario" in first else COLUMNS
    columns += tuple(column for column in COUNT_COLUMNS if column[0] in counted)
    title = " ".join(first)
    map_width = max(len(title), *(len(str(name)) for name, _, _ in rows))
    header = f"{title:<{map_width}}  {'traffic':<7}"
    for _, heading, fmt in columns:
        width = len(fmt.format(0 if "d" in fmt else 0.0))
        header += f" {heading:>{width}}"
    print(header)
    for name, density, row in rows:
        line = f"{name:<{map_width}}  {density:<7}"
        for key, _, fmt in columns:
            value = row["infraction_counts"].get(key) if key in counted else row.get(key)
            width = len(fmt.format(0 if "d" in fmt else 0.0))
            line += " " + (f"{'-':>{width}}" if value is None else fmt.format(value))
        print(line)
