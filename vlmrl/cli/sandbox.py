"""`vlmrl vlm train-sandbox`, `eval-sandbox`, `calibrate` and `caption-centres`: reproduce and check the
offline model, fit windows, check a caption recipe against a goal pair.

Only argparse at import time; torch, open_clip and the maps load inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from vlmrl.config import DEFAULT_VLM_MODEL
from vlmrl.vlm.sandbox import SANDBOX_KEY, SANDBOX_NAME, accepts_sandbox, model_folder

DEFAULT_HELD_OUT = "grid_large"
DEFAULT_CALIBRATION_TOWN = "grid_small"


def add_train_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm train-sandbox`."""
    parser = subparsers.add_parser(
        "train-sandbox",
        help="generate labelled frames and train the offline sandbox VLM (image tower against frozen MiniLM)",
        description="Renders synthetic scenes (collisions, near misses, following, clear road, off-road, ...) "
        "on the shipped towns except the held-out one, and trains the model's ViT and text projection "
        "contrastively against the frozen all-MiniLM-L6-v2 caption embeddings. Writes a model folder "
        "usable as --model / vlm.model.",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="model folder to write")
    parser.add_argument("--force", action="store_true", help="overwrite the model in an existing --out")
    parser.add_argument("--seed", type=int, default=0, help="seed of scenes, captions and initial weights")
    parser.add_argument("--minutes", type=float, default=40.0, help="training time budget (default 40)")
    parser.add_argument(
        "--steps", type=int, help="train exactly this many steps instead of filling --minutes (reproducible)"
    )
    parser.add_argument(
        "--towns",
        help="comma-separated training towns or .xodr paths (default: shipped towns but --held-out)",
    )
    parser.add_argument(
        "--held-out", default=DEFAULT_HELD_OUT, help=f"town kept out of training (default {DEFAULT_HELD_OUT})"
    )
    parser.add_argument("--batch", type=int, default=128, help="frames per step (default 128)")
    parser.add_argument(
        "--threads", type=int, help="torch CPU threads (1 is fastest when other jobs share the cores)"
    )
    parser.set_defaults(func=run_train)


def add_eval_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm eval-sandbox`."""
    parser = subparsers.add_parser(
        "eval-sandbox",
        help="ROC AUC of the CLG score per goal pair: collision + imminent-collision frames vs clear road",
        description="Renders labelled frames on MAP (clear road, collisions and imminent collisions, safe "
        "traffic), scores them with each {positive, negative} goal pair and prints ROC AUC per pair.",
    )
    parser.add_argument(
        "--model",
        default=DEFAULT_VLM_MODEL,
        help=f"model name or folder (default {DEFAULT_VLM_MODEL}, the configs' model)",
    )
    parser.add_argument(
        "--map", help="shipped town or .xodr path (default: the model's held-out town, else grid_large)"
    )
    parser.add_argument("--goals", metavar="FILE.json", help="JSON list of {name, positive, negative}")
    parser.add_argument("--frames", type=int, default=600, help="frames to render (default 600)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the evaluation scenes (default 1)")
    parser.add_argument(
        "--rollouts",
        type=int,
        default=0,
        metavar="N",
        help="also score frames of real simulator episodes until N vehicle collisions, and of N/2 autopilot "
        "episodes' queues (e.g. 40, a few minutes)",
    )
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run_eval)


def add_calibrate_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm calibrate`."""
    parser = subparsers.add_parser(
        "calibrate",
        help="derive a model's VLM-RL window [theta_min, theta_max] from simulator crashes and close traffic",
        description="Collects the frames of `eval-sandbox --rollouts N` on MAP (dense traffic, an autopilot "
        "that turns reckless, until N vehicle crashes), scores them with the --method reward's CLG score per "
        "goal pair and sets theta_min to the median score of the collision frames and theta_max to the "
        "median of the autopilot's close-traffic frames (nearest vehicle 3-10 m). Prints the medians per "
        "frame kind, how the window treats close-traffic and imminent-collision frames, and the config "
        "lines to use.",
    )
    parser.add_argument("--model", required=True, help=f"model name or folder, e.g. {SANDBOX_NAME}")
    parser.add_argument(
        "--map",
        default=DEFAULT_CALIBRATION_TOWN,
        help=f"shipped town or .xodr path (default {DEFAULT_CALIBRATION_TOWN})",
    )
    parser.add_argument(
        "--goals",
        metavar="FILE.json",
        help="JSON list of {name, positive, negative} (default: the paper's pair)",
    )
    parser.add_argument(
        "--rollouts",
        type=int,
        default=40,
        metavar="N",
        help="collect simulator episodes until N vehicle collisions (default 40)",
    )
    parser.add_argument(
        "--seed", type=int, default=1, help="seed of the episodes (default 1, as eval-sandbox)"
    )
    parser.add_argument(
        "--method",
        default="vlm_rl",
        help="the reward whose score is windowed: vlm_rl (alpha 0.5, default), vlm_rl_pos or vlm_rl_neg",
    )
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object (with every frame's score)"
    )
    parser.set_defaults(func=run_calibrate)


def add_centres_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm caption-centres`."""
    parser = subparsers.add_parser(
        "caption-centres",
        help="per situation, the CLG score the training captions set before any image is seen",
        description="For a sandbox model: per situation, the CLG score (alpha sim(pos) - (1 - alpha) "
        "sim(neg), alpha 0.5) of an image embedding at the centre of the captions the model's training "
        "pulls that situation's frames toward, per goal pair, through the model's text projection and the "
        "caption bank of this checkout (docs/offline_vlm.md). It tells how the captions order the "
        "situations for a goal pair, and where a caption edit moves a situation's training target.",
    )
    parser.add_argument(
        "--model",
        default=DEFAULT_VLM_MODEL,
        help=f"sandbox model name or folder (default {DEFAULT_VLM_MODEL})",
    )
    parser.add_argument(
        "--goals",
        metavar="FILE.json",
        help="JSON list of {name, positive, negative} (default: the shipped pairs)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run_centres)


def run_train(args: argparse.Namespace) -> int:
    """Train the offline VLM into a new model folder."""
    from vlmrl.core.errors import UserError
    from vlmrl.core.files import check_output_dir
    from vlmrl.maps import shipped_towns
    from vlmrl.maps.source import resolve_map
    from vlmrl.vlm.sandbox.model import WEIGHTS_FILE
    from vlmrl.vlm.weights import FOLDER_CONFIG

    if not (math.isfinite(args.minutes) and args.minutes > 0):
        raise UserError(f"--minutes must be a positive finite number, got {args.minutes}")
    if (args.steps is not None and args.steps < 1) or args.batch < 2:
        raise UserError("--steps must be at least 1 and --batch at least 2")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads must be at least 1, got {args.threads}")
    towns = args.towns.split(",") if args.towns else [t for t in shipped_towns() if t != args.held_out]
    if any(not town.strip() for town in towns):
        raise UserError(f"--towns {args.towns!r} has an empty name: separate town names with single commas")
    if args.held_out in towns:
        raise UserError(f"--held-out {args.held_out} is also a training town: leave it out of --towns")
    if not towns:
        raise UserError("no training towns: give --towns")
    try:
        resolve_map(args.held_out)
    except UserError as exc:
        raise UserError(f"--held-out: {exc}") from None
    check_output_dir(args.out, "--out", writes=(FOLDER_CONFIG, WEIGHTS_FILE), force=args.force)
    import torch

    from vlmrl.maps import load_map
    from vlmrl.sandbox.train import TrainSettings, train_sandbox

    if args.threads:
        torch.set_num_threads(args.threads)
    graphs = [load_map(town) for town in towns]
    settings = TrainSettings(
        towns=[g.name for g in graphs],
        held_out=[args.held_out],
        seed=args.seed,
        minutes=args.minutes,
        steps=args.steps,
        batch_size=args.batch,
    )
    train_sandbox(settings, args.out, graphs=graphs)
    return 0


def run_eval(args: argparse.Namespace) -> int:
    """Measure how well goal pairs separate danger from safe frames (ROC AUC)."""
    from vlmrl.core.errors import UserError
    from vlmrl.maps import load_map
    from vlmrl.sandbox.calibrate import check_goals
    from vlmrl.sandbox.evaluate import DEFAULT_GOALS, evaluate, load_goals
    from vlmrl.vlm import load_encoder

    if args.rollouts < 0:
        raise UserError(f"--rollouts must be 0 or more (got {args.rollouts})")
    goals = load_goals(args.goals or DEFAULT_GOALS)
    check_goals(goals)
    encoder = load_encoder(args.model, device=args.device)
    graph = load_map(args.map or _held_out_town(args.model))
    result = evaluate(
        encoder,
        graph,
        goals,
        n_frames=args.frames,
        seed=args.seed,
        progress=not args.json,
        rollout_collisions=args.rollouts,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    counts = result["frames"]
    print(
        f"{result['model']} on {result['map']} (seed {result['seed']}): "
        + _counts(counts)
        + " rendered frames"
    )
    print(
        "ROC AUC of danger (collision + imminent) vs clear road, collision / imminent alone, danger vs"
        " traffic at a distance and vs close traffic (rollouts only)"
    )
    _print_table(result["pairs"], lambda p: p)
    if "rollouts" in result["pairs"][0]:
        print(f"simulator rollouts: {_counts(result['rollout_frames'])} frames")
        _print_table(result["pairs"], lambda p: p["rollouts"])
        first = result["pairs"][0]
        print(f"CLG score 0.5 (sim_pos - sim_neg) of pair {first['name']!r}, 5th / 50th / 95th percentile:")
        for kind, (low, mid, high) in first["rollout_clg_percentiles"].items():
            print(f"  {kind.replace('_', ' '):<14} {low:+.3f} {mid:+.3f} {high:+.3f}")
        queue_auc = first["rollouts"]["auc_queued_ahead_vs_close_traffic"]
        print(
            f"standing in a queue ahead vs close traffic, pair {first['name']!r}: AUC "
            + ("-" if queue_auc is None else f"{queue_auc:.3f}")
            + f" ({result['rollout_frames']['queued_ahead']} frames)"
        )
        print(f"last second vs close traffic by the ego's speed, pair {first['name']!r}:")
        for band in first["rollouts"]["last_second_by_ego_speed"]:
            low, high = band["speed_kmh"]
            where = f"{low:.0f}-{high:.0f} km/h" if high is not None else f"{low:.0f}+ km/h"
            auc = "-" if band["auc"] is None else f"{band['auc']:.3f}"
            print(f"  {where:<11} AUC {auc:>5} ({band['frames']} frames)")
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    """Derive theta_min / theta_max per goal pair; print them with the config lines to use."""
    from vlmrl.core.errors import UserError
    from vlmrl.maps import load_map
    from vlmrl.sandbox.calibrate import PAPER_PAIR, calibrate, check_goals, check_method
    from vlmrl.sandbox.evaluate import load_goals
    from vlmrl.vlm import load_encoder

    if args.rollouts < 1:
        raise UserError(f"--rollouts must be at least 1 (got {args.rollouts})")
    check_method(args.method)
    goals = load_goals(args.goals) if args.goals else [PAPER_PAIR]
    check_goals(goals)
    graph = load_map(args.map)
    encoder = load_encoder(args.model, device=args.device)
    result = calibrate(
        encoder, graph, goals, args.rollouts, args.seed, progress=not args.json, method=args.method
    )
    failed = [pair["error"] for pair in result["pairs"] if pair["window"] is None]
    if len(failed) == len(result["pairs"]):
        raise UserError("; ".join(failed))
    if args.json:
        print(json.dumps(result))
    else:
        _print_calibration(result, args.model)
    if failed:
        raise UserError("; ".join(failed))
    return 0


def _print_calibration(result: dict, model: str) -> None:
    from vlmrl.rewards.vlm_methods import ClgParams

    v_max = ClgParams().v_max_kmh
    alpha = result["alpha"]
    print(
        f"{result['model']} on {result['map']} (seed {result['seed']}, episodes until {result['rollouts']} "
        f"vehicle crashes, {result['seconds']:.0f} s): {_counts(result['frames'])} frames"
    )
    print(
        f"CLG score {alpha:g} sim(pos) - {1 - alpha:g} sim(neg) ({result['method']}); theta_min = median of "
        f"the collision frames, theta_max = median of the close-traffic frames; use with vlm.model: {model}"
    )
    for pair in result["pairs"]:
        if pair["window"] is None:
            continue
        window, fractions = pair["window"], pair["fractions"]
        print(f"\npair {pair['name']!r}: + {pair['positive']!r} / - {pair['negative']!r}")
        medians = ", ".join(f"{k.replace('_', ' ')} {v:+.3f}" for k, v in pair["medians"].items())
        print(f"  median CLG      {medians}")
        print(f"  window          theta_min {window['theta_min']:+.4f}, theta_max {window['theta_max']:+.4f}")
        for kind in ("close_traffic", "imminent"):
            if kind not in fractions:
                continue
            share, norm = fractions[kind], pair["median_normalised"][kind]
            print(
                f"  {kind.replace('_', ' '):<15} {share['below_theta_min']:6.1%} below theta_min, "
                f"{share['above_theta_max']:6.1%} above theta_max; median normalised {norm:.2f} "
                f"(target {norm * v_max:.1f} km/h of {v_max:g})"
            )
        config = pair["config"]
        print(f"  --set           {config['command_line']}")
        print(f"  YAML (reward:)  {config['yaml']}")
        if config["yaml_vlm"]:
            print(f"  YAML (vlm:)     {config['yaml_vlm']}")


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {kind.replace('_', ' ')}" for kind, n in counts.items())


def _print_table(pairs: list[dict], aucs) -> None:
    print(
        f"  {'pair':<14} {'AUC':>6} {'coll.':>6} {'immin.':>6} {'traffic':>7} {'close':>6}"
        "  negative / positive goal"
    )
    for pair in pairs:
        row = aucs(pair)
        cells = [
            "   n/a" if row[k] is None else f"{row[k]:6.3f}"
            for k in ("auc", "auc_collision", "auc_imminent", "auc_vs_safe_traffic", "auc_vs_close_traffic")
        ]
        print(f"  {pair['name']:<14} {' '.join(cells)}  {pair['negative']!r} / {pair['positive']!r}")


def _held_out_town(model: str) -> str:
    """The first town a sandbox model folder was told to keep out of training, else the default."""
    from vlmrl.vlm.sandbox.model import read_config

    if not accepts_sandbox(model):
        return DEFAULT_HELD_OUT
    held_out = read_config(model_folder(model))[SANDBOX_KEY].get("settings", {}).get("held_out") or [
        DEFAULT_HELD_OUT
    ]
    return held_out[0]


def run_centres(args: argparse.Namespace) -> int:
    """Print each situation's caption-centre CLG score per goal pair."""
    from vlmrl.core.errors import UserError
    from vlmrl.sandbox.calibrate import check_goals
    from vlmrl.sandbox.centres import caption_centre_scores
    from vlmrl.sandbox.evaluate import DEFAULT_GOALS, load_goals
    from vlmrl.vlm.sandbox.model import load_model, tokenizer_for

    if not accepts_sandbox(args.model):
        raise UserError(
            f"--model {args.model} is not a sandbox model (a shipped vlmrl-sandbox name or a folder written by "
            "`vlmrl vlm train-sandbox`): the centres need the captions the model was trained on"
        )
    goals = load_goals(args.goals or DEFAULT_GOALS)
    check_goals(goals)
    model, config = load_model(model_folder(args.model))
    scores = caption_centre_scores(model, tokenizer_for(config["model_cfg"]), goals, progress=not args.json)
    if args.json:
        print(json.dumps({"model": args.model, "alpha": 0.5, "situations_on_a_road": scores}))
        return 0
    names = list(scores)
    print(f"{args.model}: CLG score of each situation's caption centre (on a road), per goal pair")
    print(f"{'situation':<22}" + "".join(f"{name:>15}" for name in names))
    for situation in scores[names[0]]:
        print(f"{situation:<22}" + "".join(f"{scores[name][situation]:>+15.3f}" for name in names))
    return 0
