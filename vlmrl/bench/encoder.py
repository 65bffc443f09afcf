"""Encoder speed: images/s and ms per batch, plus scoring+synthesis for 256 frames (target < 1 ms beyond the encoder)."""

from __future__ import annotations

import argparse
import time

import numpy as np

SCORING_TARGET_MS = 1.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of `vlmrl bench encoder` (model, batch sizes, frame size, device, precision)."""
    parser.add_argument("--model", default=None, help="model to time (default: the config's vlm.model)")
    parser.add_argument(
        "--random-init",
        action="store_true",
        help="time the architecture of --model with random weights (no download)",
    )
    parser.add_argument("--batch", type=int, default=64, help="images per encoder batch (default 64)")
    parser.add_argument("--batches", type=int, default=10, help="timed batches, median kept (default 10)")
    parser.add_argument(
        "--frame", default="224x224", help="frame size HxW fed to the encoder (default 224x224)"
    )
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16", "fp16"])
    parser.add_argument(
        "--scoring-batch", type=int, default=256, help="frames per scoring+synthesis call (default 256)"
    )
    parser.add_argument("--seed", type=int, default=0)


def _frame_shape(text: str) -> tuple[int, int]:
    from vlmrl.core.errors import UserError

    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--frame {text!r}: expected HxW, e.g. 224x224") from None
    if height < 1 or width < 1:
        raise UserError(f"--frame {text!r}: both sides must be positive")
    return height, width


def _median_ms(step, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def _load(args: argparse.Namespace, model: str):
    if args.random_init:
        from vlmrl.vlm.open_clip_backend import OpenClipEncoder

        arch = model.partition("/")[0].partition("@")[0]
        return OpenClipEncoder.random_init(
            arch, seed=args.seed, device=args.device, batch_size=args.batch, precision=args.precision
        )
    from vlmrl.vlm import load_encoder

    return load_encoder(model, device=args.device, batch_size=args.batch, precision=args.precision)


def random_states(n: int, rng: np.random.Generator):
    """A batch of plausible driving states for timing the reward functions."""
    from vlmrl.core.state import DrivingState

    state = DrivingState.zeros(n)
    state.speed_kmh[:] = rng.uniform(0, 35, n)
    state.longitudinal_speed_ms[:] = state.speed_kmh / 3.6
    state.lateral_offset_m[:] = rng.normal(0, 0.5, n)
    state.lateral_offset_std_m[:] = rng.uniform(0, 0.3, n)
    state.heading_error_rad[:] = rng.normal(0, 0.1, n)
    state.steer[:] = rng.uniform(-1, 1, n)
    state.distance_step_m[:] = state.speed_kmh / 3.6 / 15
    return state


def time_rewards(encoder, n: int, rng: np.random.Generator, repeats: int = 200) -> dict[str, float]:
    """Median ms of score + reward for n frames, per registered method (image embeddings already computed)."""
    from vlmrl.rewards import REGISTRY

    embeddings = rng.normal(size=(n, encoder.embed_dim)).astype(np.float32)
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    state = random_states(n, rng)
    timings = {}
    for name, cls in REGISTRY.items():
        method = cls()
        text = method.embed_prompts(encoder)
        timings[name] = round(
            _median_ms(lambda m=method, t=text: m.reward(m.score(embeddings, t), state), repeats), 4
        )
    return timings


def run(args: argparse.Namespace) -> dict:
    """Time the encoder (ms per batch, images/s) and score + reward of every registered method; one JSON dict."""
    import torch

    from vlmrl.config import VlmConfig
    from vlmrl.core.errors import UserError

    if args.batch < 1 or args.batches < 1 or args.scoring_batch < 1:
        raise UserError("--batch, --batches and --scoring-batch must be positive")
    model = args.model or VlmConfig().model
    height, width = _frame_shape(args.frame)
    rng = np.random.default_rng(args.seed)
    encoder = _load(args, model)
    frames = rng.integers(0, 256, (args.batch, height, width, 3), dtype=np.uint8)
    for _ in range(2):  # warm-up: allocator, kernels, autotuning
        encoder.encode_images(frames)

    def encode_batch() -> None:
        encoder.encode_images(frames)
        if encoder.device.type == "cuda":
            torch.cuda.synchronize()

    ms_per_batch = _median_ms(encode_batch, args.batches)
    scoring = time_rewards(encoder, args.scoring_batch, rng)
    return {
        "model": encoder.name,
        "device": str(encoder.device),
        "precision": str(encoder.image_precision).removeprefix("torch."),
        "torch_threads": torch.get_num_threads(),
        "embed_dim": encoder.embed_dim,
        "frame": [height, width],
        "batch": args.batch,
        "ms_per_batch": round(ms_per_batch, 2),
        "images_per_s": round(args.batch / (ms_per_batch / 1e3), 1),
        "scoring_batch": args.scoring_batch,
        "scoring_ms": {
            "vlm_rl": scoring["vlm_rl"],
            "max_over_methods": max(scoring.values()),
            "per_method": scoring,
        },
        "scoring_target_ms": SCORING_TARGET_MS,
        "scoring_within_target": scoring["vlm_rl"] < SCORING_TARGET_MS,
    }
