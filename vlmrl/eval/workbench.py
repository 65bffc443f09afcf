"""Prompt workbench: score an image sequence against a contrasting goal pair and plot it (paper Fig. 11).

A person refining language goals looks at where sim(pos), sim(neg) and the CLG score move along a
sequence of frames (an approach, a collision, leaving the road) and whether the normalised score drops.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlmrl.core.encoder import Encoder
from vlmrl.core.errors import UserError
from vlmrl.rewards import semantic

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


@dataclass(frozen=True)
class GoalScores:
    """Per-frame similarities to both goals, the CLG score (Eq. 7) and its normalised value (Eq. 10)."""

    sim_pos: np.ndarray
    sim_neg: np.ndarray
    clg: np.ndarray
    normalised: np.ndarray


def image_paths(inputs: list[str]) -> list[Path]:
    """Image files from files and folders (a folder contributes its images in name order)."""
    paths: list[Path] = []
    for item in inputs:
        path = Path(item).expanduser()
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise UserError(f"folder {path} holds no images ({', '.join(IMAGE_SUFFIXES)})")
            paths.extend(found)
        elif path.is_file():
            paths.append(path)
        else:
            raise UserError(f"image {path} not found: give image files or folders of images")
    return paths


def read_rgb(path: Path) -> np.ndarray:
    """An image file as uint8 (H, W, 3) RGB (grey is repeated, alpha dropped)."""
    import imageio.v3 as iio

    try:
        image = np.asarray(iio.imread(path))
    except Exception as exc:  # imageio raises format-specific errors
        raise UserError(f"cannot read image {path} ({type(exc).__name__}): give a PNG or JPEG file") from None
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] < 3:
        raise UserError(f"image {path} has shape {image.shape}: expected an RGB image")
    if image.dtype != np.uint8:
        image = (image.astype(np.float64) / np.iinfo(image.dtype).max * 255).round().astype(np.uint8)
    return np.ascontiguousarray(image[:, :, :3])


def encode_frames(encoder: Encoder, frames: list[np.ndarray]) -> np.ndarray:
    """Embed frames of possibly different sizes, batching those that share a size."""
    out = np.empty((len(frames), encoder.embed_dim), dtype=np.float32)
    by_shape: dict[tuple[int, ...], list[int]] = {}
    for index, frame in enumerate(frames):
        by_shape.setdefault(frame.shape, []).append(index)
    for indices in by_shape.values():
        out[indices] = encoder.encode_images(np.stack([frames[i] for i in indices]))
    return out


def score_goals(
    image_embeddings: np.ndarray,
    goal_embeddings: np.ndarray,
    alpha: float = 0.5,
    theta_min: float = -0.015,
    theta_max: float = 0.0,
) -> GoalScores:
    """Scores of (N, D) unit image embeddings against the (2, D) [positive, negative] goal embeddings."""
    sim_pos = semantic.similarity(image_embeddings, goal_embeddings[0])
    sim_neg = semantic.similarity(image_embeddings, goal_embeddings[1])
    clg = semantic.clg_score(sim_pos, sim_neg, alpha)
    return GoalScores(sim_pos, sim_neg, clg, semantic.normalise_score(clg, theta_min, theta_max))


def plot_scores(
    frames: list[np.ndarray],
    scores: GoalScores,
    out: Path,
    theta: tuple[float, float],
    title: str,
    max_thumbnails: int = 8,
) -> Path:
    """A row of frames over the sequence, then sim(pos)/sim(neg), then CLG with its thresholds and r'_CLG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    n = len(frames)
    shown = np.unique(np.linspace(0, n - 1, min(n, max_thumbnails)).round().astype(int))
    fig = plt.figure(figsize=(max(8.0, 1.6 * len(shown)), 7.5), constrained_layout=True)
    grid = fig.add_gridspec(3, len(shown), height_ratios=[1.1, 1.0, 1.0])
    for column, index in enumerate(shown):
        ax = fig.add_subplot(grid[0, column])
        ax.imshow(frames[index])
        ax.set_title(f"step {index}", fontsize=9)
        ax.axis("off")
    steps = np.arange(n)
    ax_sim = fig.add_subplot(grid[1, :])
    ax_sim.plot(steps, scores.sim_pos, color="tab:green", marker=".", label="sim(image, positive goal)")
    ax_sim.plot(steps, scores.sim_neg, color="tab:red", marker=".", label="sim(image, negative goal)")
    ax_sim.set_ylabel("cosine similarity")
    ax_sim.legend(loc="best", fontsize=8)
    ax_sim.grid(alpha=0.3)
    ax_clg = fig.add_subplot(grid[2, :], sharex=ax_sim)
    ax_clg.axhspan(
        theta[0], theta[1], color="tab:blue", alpha=0.1, label=f"θ band [{theta[0]:g}, {theta[1]:g}]"
    )
    ax_clg.plot(steps, scores.clg, color="tab:blue", marker=".", label="CLG score (Eq. 7)")
    ax_clg.set_ylabel("CLG score")
    ax_clg.set_xlabel("step (image index)")
    ax_clg.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_clg.grid(alpha=0.3)
    ax_norm = ax_clg.twinx()
    ax_norm.plot(steps, scores.normalised, color="0.4", linestyle="--", label="normalised r'_CLG (Eq. 10)")
    ax_norm.set_ylim(-0.05, 1.05)
    ax_norm.set_ylabel("normalised")
    handles = ax_clg.get_legend_handles_labels()[0] + ax_norm.get_legend_handles_labels()[0]
    ax_clg.legend(handles=handles, loc="best", fontsize=8)
    fig.suptitle(title, fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
