"""`vlmrl vlm <command>`: vision-language model tools; one `add_*_command` per sub-command.

Heavy imports (torch, open_clip) happen inside the command functions so `vlmrl --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from vlmrl.cli.sandbox import add_calibrate_parser, add_centres_parser, add_eval_parser, add_train_parser


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm` and its sub-commands."""
    parser = subparsers.add_parser("vlm", help="vision-language models: score prompts on images")
    vlm_sub = parser.add_subparsers(dest="vlm_command", metavar="COMMAND", required=True)
    add_score_command(vlm_sub)
    add_train_parser(vlm_sub)
    add_eval_parser(vlm_sub)
    add_calibrate_parser(vlm_sub)
    add_centres_parser(vlm_sub)


def add_score_command(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl vlm score` (the prompt workbench)."""
    parser = subparsers.add_parser(
        "score",
        help="score images against a contrasting goal pair (sim_pos, sim_neg, CLG, normalised)",
        description="Prompt workbench: per image, the similarity to the positive and the negative goal, "
        "the CLG score alpha*sim_pos - (1-alpha)*sim_neg and its normalised value (paper Eq. 7 and 10). "
        "The model, goals, alpha and window default to those of --config, so the scores are the ones its "
        "training would see.",
    )
    parser.add_argument(
        "images", nargs="+", metavar="IMAGE", help="image files or folders of images, in order"
    )
    parser.add_argument(
        "--config",
        default="vlm_rl",
        help="config whose vlm section and CLG params are the defaults (a shipped name or a YAML "
        "file; default vlm_rl)",
    )
    parser.add_argument(
        "--model",
        help="model name, folder or checkpoint (default: the config's vlm.model; OpenCLIP by ARCH/TAG, e.g. "
        "ViT-bigG-14/laion2b_s39b_b160k, the paper's)",
    )
    parser.add_argument("--pos", help="positive language goal (default: the config's)")
    parser.add_argument("--neg", help="negative language goal (default: the config's)")
    parser.add_argument(
        "--alpha", type=float, help="weight of the positive goal, beta = 1-alpha (default: the config's)"
    )
    parser.add_argument(
        "--theta-min", type=float, help="normalisation lower threshold (default: the config's)"
    )
    parser.add_argument(
        "--theta-max", type=float, help="normalisation upper threshold (default: the config's)"
    )
    parser.add_argument("--device", help="auto, cpu, cuda or cuda:N (default: the config's vlm.device)")
    parser.add_argument("--batch", type=int, help="images per encoder batch (default: the config's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--plot", type=Path, metavar="OUT.png", help="draw the scores over the sequence")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    parser.set_defaults(func=run_score)


def _fill_from_config(args: argparse.Namespace) -> None:
    """Take what the command line left out (model, goals, alpha, window, device, batch) from --config."""
    from vlmrl.config import load_config
    from vlmrl.core.errors import UserError
    from vlmrl.rewards import reward_method_from_config
    from vlmrl.rewards.vlm_methods import ClgParams

    config = load_config(args.config)
    params = reward_method_from_config(config).params
    if not isinstance(params, ClgParams):
        raise UserError(
            f"config {args.config}: its reward {config.reward.method!r} has no CLG score; give --config "
            "with reward vlm_rl, vlm_rl_pos or vlm_rl_neg (e.g. vlm_rl)"
        )
    defaults = {
        "model": config.vlm.model,
        "device": config.vlm.device,
        "batch": config.vlm.batch_size,
        "pos": params.positive_goal,
        "neg": params.negative_goal,
        "alpha": params.alpha,
        "theta_min": params.theta_min,
        "theta_max": params.theta_max,
    }
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)


def run_score(args: argparse.Namespace) -> int:
    """Score images against a goal pair; print the table, optionally plot it."""
    from vlmrl.core.errors import UserError
    from vlmrl.core.files import FIGURE_SUFFIXES, check_output_file
    from vlmrl.eval.workbench import encode_frames, image_paths, plot_scores, read_rgb, score_goals
    from vlmrl.vlm import load_encoder

    _fill_from_config(args)
    for flag, goal in (("--pos", args.pos), ("--neg", args.neg)):
        if not goal.strip():
            raise UserError(f"{flag} is empty: give the language goal as a sentence")
    if not 0.0 <= args.alpha <= 1.0:
        raise UserError(f"--alpha {args.alpha}: must lie in [0, 1]")
    if not (math.isfinite(args.theta_min) and math.isfinite(args.theta_max)):
        raise UserError(
            f"--theta-min {args.theta_min} and --theta-max {args.theta_max} must be finite numbers"
        )
    if not args.theta_min < args.theta_max:
        raise UserError(f"--theta-min {args.theta_min} must be below --theta-max {args.theta_max}")
    if args.batch < 1:
        raise UserError(f"--batch must be at least 1, got {args.batch}")
    if args.plot:
        check_output_file(args.plot, "--plot", args.force, FIGURE_SUFFIXES)
    paths = image_paths(args.images)
    frames = [read_rgb(p) for p in paths]
    encoder = load_encoder(args.model, device=args.device, batch_size=args.batch)
    scores = score_goals(
        encode_frames(encoder, frames),
        encoder.encode_text([args.pos, args.neg]),
        args.alpha,
        args.theta_min,
        args.theta_max,
    )
    rows = [
        {
            "image": str(path),
            "sim_pos": float(scores.sim_pos[i]),
            "sim_neg": float(scores.sim_neg[i]),
            "clg": float(scores.clg[i]),
            "normalised": float(scores.normalised[i]),
        }
        for i, path in enumerate(paths)
    ]
    if args.plot:
        title = f"{encoder.name}: + {args.pos!r} / - {args.neg!r}"
        plot_scores(frames, scores, args.plot, (args.theta_min, args.theta_max), title)
    if args.json:
        header = {"model": encoder.name, "positive": args.pos, "negative": args.neg, "alpha": args.alpha}
        thresholds = {"theta_min": args.theta_min, "theta_max": args.theta_max}
        print(json.dumps({**header, **thresholds, "images": rows}, indent=2))
        return 0
    width = max(len(r["image"]) for r in rows)
    print(f"{'image':<{width}}  {'sim_pos':>8}  {'sim_neg':>8}  {'clg':>8}  {'norm':>6}")
    for r in rows:
        print(
            f"{r['image']:<{width}}  {r['sim_pos']:8.4f}  {r['sim_neg']:8.4f}  {r['clg']:8.4f}  {r['normalised']:6.3f}"
        )
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0
