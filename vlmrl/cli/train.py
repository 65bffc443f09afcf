"""`vlmrl train`: train a policy with one of the paper's methods (SAC or PPO, labelled rewards)."""

from __future__ import annotations

import argparse
import math
import signal
import sys
from pathlib import Path

from vlmrl.core.errors import UserError

DEFAULT_CONFIG = "vlm_rl"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vlmrl train`."""
    parser = subparsers.add_parser(
        "train",
        help="train a driving policy (default: VLM-RL with the offline VLM on the small shipped town)",
        description="Train with SB3 SAC/PPO; rewards are labelled in batches off the critical path. "
        "Writes config.yaml, progress.csv, TensorBoard events and checkpoints into the run folder.",
    )
    parser.add_argument("--config", help=f"shipped config name or YAML file (default: {DEFAULT_CONFIG})")
    parser.add_argument("--list", action="store_true", help="list the shipped configs and exit")
    parser.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help="override a config key"
    )
    parser.add_argument("--steps", type=int, help="total env steps (train.total_steps)")
    parser.add_argument(
        "--minutes",
        type=float,
        metavar="M",
        help="wall-clock training budget in minutes (train.budget_minutes); without --steps the budget alone "
        "ends the run and the learning rate keeps its start value",
    )
    parser.add_argument(
        "--cpu-minutes",
        type=float,
        metavar="M",
        help="process CPU-time training budget in minutes (train.budget_cpu_minutes); as --minutes",
    )
    parser.add_argument("--seed", type=int, help="random seed")
    parser.add_argument("--n-envs", type=int, help="parallel environments (subprocesses when > 1)")
    parser.add_argument("--run-dir", type=Path, help="run folder (default: runs/<config>-<time>)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --run-dir (replay buffer too); --steps, --minutes and --cpu-minutes "
        "then replace its totals",
    )
    parser.add_argument(
        "--profile", choices=("cpu", "gpu"), help="update-work sizing (default: gpu with CUDA, else cpu)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Resolve the config, check everything, train, print the closing summary; the exit code (130 or 143
    after SIGINT or SIGTERM, 3 when a world lost its server)."""
    from vlmrl.core.errors import WorldConnectionLost

    if args.list:
        print_config_list()
        return 0
    for name in ("steps", "n_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise UserError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    budgets = budget_overrides(args)
    from vlmrl.rl.checkpoints import check_resume, last_model
    from vlmrl.rl.profiles import refit_to_this_machine
    from vlmrl.rl.training import UNTIL_BUDGET_STEPS, Trainer, check_run_dir, default_run_dir, resolve_config

    resume = None
    if args.resume:
        if args.run_dir is None:
            raise UserError("--resume needs --run-dir: the folder of the run to continue")
        extra = [
            flag
            for flag, given in (
                ("--config", args.config),
                ("--set", args.sets),
                ("--seed", args.seed),
                ("--n-envs", args.n_envs),
                ("--profile", args.profile),
            )
            if given
        ]
        if extra:
            raise UserError(
                f"--resume continues the saved config; drop {', '.join(extra)} "
                "(only --steps, --minutes and --cpu-minutes may change)"
            )
        resume = check_resume(args.run_dir, args.steps, budgets)
        config = resume.config
        note = refit_to_this_machine(config)
        if note:
            print(f"vlmrl train: {note}", file=sys.stderr)
        run_dir = args.run_dir
    else:
        config = resolve_config(
            args.config or DEFAULT_CONFIG,
            [*(args.sets or []), *budgets],
            args.profile,
            UNTIL_BUDGET_STEPS if budgets and args.steps is None else args.steps,
            args.seed,
            args.n_envs,
        )
        run_dir = args.run_dir or default_run_dir(config)
        check_run_dir(run_dir)
    validate = None
    if config.train.validate_every or config.train.validate_every_minutes is not None:
        from vlmrl.eval.validation import validator

        validate = validator(config)
    trainer = Trainer(config, run_dir, resume=resume, show_progress=not args.no_progress, validator=validate)
    where = f"resuming at step {resume.steps}" if resume is not None else "from the start"
    header = (
        f"vlmrl train: {config.name} ({config.algo.name.upper()}, reward {config.reward.method}, "
        f"profile {config.profile.name}) {where} -> {run_dir}"
    )
    try:
        summary = trainer.run(on_ready=lambda: print(header, file=sys.stderr, flush=True))
    except WorldConnectionLost as exc:  # checkpointed by the trainer
        print(f"vlmrl: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:  # a second stop signal: no new checkpoint
        kept = (
            f"its last checkpoint is kept: continue with: vlmrl train --run-dir {run_dir} --resume"
            if last_model(run_dir) is not None
            else "nothing was saved"
        )
        print(f"vlmrl train: stopped at once; {kept}", file=sys.stderr)
        return 128 + (trainer.stop_signal or signal.SIGINT)
    if not all(math.isnan(v) for v in summary.metrics.values()):
        metrics = " ".join(f"{k}={v:.3g}" for k, v in summary.metrics.items())
        episodes = f"last {config.train.metrics_window} episodes: {metrics}"
    else:
        episodes = "no episode has finished yet, so no episode metrics"
    state = "interrupted" if summary.interrupted else "finished"
    if summary.budget_spent:
        state = "stopped at its time budget"
    print(
        f"vlmrl train: {state} at step {summary.steps} ({summary.env_steps_per_second:.1f} env steps/s); "
        + episodes,
        file=sys.stderr,
    )
    if summary.interrupted:
        name = signal.Signals(summary.stop_signal or signal.SIGINT).name
        print(
            f"vlmrl train: {name}: checkpoint saved; continue with: vlmrl train --run-dir {run_dir} --resume",
            file=sys.stderr,
        )
        return 128 + (summary.stop_signal or signal.SIGINT)
    return 0


def budget_overrides(args: argparse.Namespace) -> list[str]:
    """`--minutes` and `--cpu-minutes` as config overrides (train.budget_minutes, train.budget_cpu_minutes);
    UserError for a budget that is not a positive, finite number of minutes."""
    overrides = []
    for flag, value, key in (
        ("--minutes", args.minutes, "train.budget_minutes"),
        ("--cpu-minutes", args.cpu_minutes, "train.budget_cpu_minutes"),
    ):
        if value is None:
            continue
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"{flag} must be a positive number of minutes, got {value:g}")
        overrides.append(f"{key}={value!r}")
    return overrides


def print_config_list() -> None:
    """Print every shipped config with its method and algorithm."""
    from vlmrl.config import list_configs, load_config

    rows = []
    for name in list_configs():
        config = load_config(name)
        rows.append(
            (
                name,
                config.algo.name.upper(),
                config.reward.method,
                config.vlm.model if _needs_vlm(config) else "-",
            )
        )
    width = max(len(r[0]) for r in rows)
    print(f"{'config':<{width}}  algo  reward          vlm")
    for name, algo, method, model in rows:
        print(f"{name:<{width}}  {algo:<4}  {method:<14}  {model}")


def _needs_vlm(config) -> bool:
    from vlmrl.rewards import REGISTRY

    cls = REGISTRY.get(config.reward.method)
    return bool(cls and cls.needs_vlm)
