"""Training throughput: env steps/s, gradient updates/s, labeller frames/s and lag, peak memory.

Runs the config's real training loop (no checkpoints) for --steps env steps and measures the window
after the algorithm's warm-up (SAC's learning_starts), so the numbers include the update work. With
--vs METHOD (e.g. `chen`) the same run is repeated with that reward method in the same process, and
`ratio_vs_baseline` compares the two (the issue's target: VLM-RL with the offline model >= 0.8 of chen).
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `vlmrl bench train` (config, steps, overrides, profile, --vs method)."""
    parser.add_argument(
        "--config", default="vlm_rl", help="shipped config name or YAML file (default vlm_rl)"
    )
    parser.add_argument("--steps", type=int, default=4000, help="env steps per run (default 4000)")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--profile", choices=("cpu", "gpu"), help="default: gpu with CUDA, else cpu")
    parser.add_argument("--n-envs", type=int, help="parallel environments")
    parser.add_argument("--seed", type=int, help="random seed")
    parser.add_argument("--vs", metavar="METHOD", help="also run the same config with this reward method")
    parser.add_argument(
        "--warmup", type=int, help="env steps excluded from the rates (default: SAC learning_starts, PPO 0)"
    )


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure the config's training loop (and the --vs method's, with their ratio) after the warm-up."""
    from vlmrl.core.errors import UserError
    from vlmrl.rl.training import resolve_config

    if args.steps < 1:
        raise UserError(f"--steps must be at least 1, got {args.steps}")
    config = resolve_config(args.config, args.sets, args.profile, args.steps, args.seed, args.n_envs)
    result = {"config": config.name, "profile": config.profile.name, **measure(config, args.warmup)}
    if args.vs:
        baseline = resolve_config(
            args.config,
            [*args.sets, f"reward.method={args.vs}", "reward.params={}"],
            args.profile,
            args.steps,
            args.seed,
            args.n_envs,
        )
        measured = measure(baseline, args.warmup)
        result["baseline_method"] = args.vs
        result |= {f"baseline_{key}": value for key, value in measured.items() if key != "peak_rss_mb"}
        result["ratio_vs_baseline"] = result["env_steps_per_second"] / max(
            measured["env_steps_per_second"], 1e-9
        )
    result["peak_rss_mb"] = peak_rss_mb()
    result["cpu_count"] = os.cpu_count()
    result["machine"] = platform.processor() or platform.machine()
    return result


def measure(config, warmup: int | None) -> dict[str, Any]:
    """One run of `config` without checkpoints; rates over the steps after the warm-up."""
    from vlmrl.core.errors import UserError
    from vlmrl.rl.training import Trainer

    if warmup is None:
        warmup = config.algo.sac.learning_starts if config.algo.name == "sac" else 0
    if warmup >= config.train.total_steps:
        raise UserError(
            f"--steps {config.train.total_steps} leaves nothing after the {warmup}-step warm-up: "
            "raise --steps or lower --warmup"
        )
    trainer = Trainer(config, None, show_progress=True, checkpoints=False, measure_from=warmup)
    summary = trainer.run()
    window = summary.window
    result = {
        "reward_method": config.reward.method,
        "vlm_model": config.vlm.model if trainer.method.needs_vlm else None,
        "steps": summary.steps,
        "measured_from_step": warmup,
        "measured_steps": int(window["measured_steps"]),
        "env_steps_per_second": round(window["env_steps_per_second"], 2),
        "updates_per_second": round(window["updates_per_second"], 2),
        "labeller_frames_per_second": round(window["labeller_frames_per_second"], 1),
        "labeller_busy_fraction": round(window["labeller_busy_fraction"], 3),
        "labeller_lag_steps": round(window["labeller_lag_steps"], 1),
        "labeller_lag_steps_max": window["labeller_lag_steps_max"],
        "whole_run_env_steps_per_second": round(summary.env_steps_per_second, 2),
        # CPU time per step: the training thread (env, policy, SGD) bounds the rate on dedicated cores
        # to 1000 / main_thread_cpu_ms_per_step while the labeller fits on another core.
        "main_thread_cpu_ms_per_step": round(window["main_thread_cpu_ms_per_step"], 2),
        "process_cpu_ms_per_step": round(window["process_cpu_ms_per_step"], 2),
        "uncontended_env_steps_per_second_bound": round(1000.0 / window["main_thread_cpu_ms_per_step"], 1),
        "peak_rss_mb": peak_rss_mb(),
    }
    if summary.worker_peak_rss_mb is not None:  # a forkserver's child: not in this process's getrusage
        result["worker_peak_rss_mb"] = round(summary.worker_peak_rss_mb, 1)
    return result


def peak_rss_mb() -> float:
    """Peak resident memory of this process plus the largest child (subprocess envs), in MB; a collection
    worker's is `worker_peak_rss_mb`."""
    from vlmrl.rl.monitor import peak_rss_mb as process_peak_rss_mb

    return round(process_peak_rss_mb() + process_peak_rss_mb(resource.RUSAGE_CHILDREN), 1)
