"""Semantic scores from unit embeddings: cosine similarity, CLG (Eq. 7), its normalisation (Eq. 10), VLM-RM.

Pure numpy on (N, D) image embeddings and (D,) goal embeddings; every function is vectorised over N.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# The VLM-RM/VLM-SR/RoboCLIP prompts of the reference (the paper's goal pair is in vlmrl.core.vocabulary).
SAFE_DRIVING_TARGET = "A car is driving safely"
CAR_BASELINE = "A car"


def similarities(
    image_embeddings: np.ndarray, goal_embeddings: np.ndarray | Sequence[np.ndarray]
) -> np.ndarray:
    """Cosine similarities (Eq. 5) of unit image rows with unit goal rows: (N, D), (K, D) -> (N, K) float64.

    The product runs in the embeddings' own float dtype (no (N, D) float64 copy), the result is float64.
    """
    x = np.asarray(image_embeddings)
    dtype = x.dtype if x.dtype in (np.float32, np.float64) else np.float64
    goals = np.asarray(goal_embeddings, dtype=dtype).reshape(-1, x.shape[-1])
    return (x.astype(dtype, copy=False) @ goals.T).astype(np.float64)


def similarity(image_embeddings: np.ndarray, goal_embedding: np.ndarray) -> np.ndarray:
    """Cosine similarity of each unit image row with one unit goal: (N, D), (D,) -> (N,)."""
    return similarities(image_embeddings, goal_embedding)[:, 0]


def clg_score(sim_pos: np.ndarray, sim_neg: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """R_CLG = alpha*sim_pos - beta*sim_neg with beta = 1 - alpha (Eq. 7); alpha = 1 or 0 = one goal only."""
    return alpha * np.asarray(sim_pos, dtype=np.float64) - (1.0 - alpha) * np.asarray(
        sim_neg, dtype=np.float64
    )


def normalise_score(score: np.ndarray, theta_min: float, theta_max: float) -> np.ndarray:
    """Eq. 10: (clip(score, theta_min, theta_max) - theta_min) / (theta_max - theta_min), in [0, 1]."""
    return (np.clip(score, theta_min, theta_max) - theta_min) / (theta_max - theta_min)


def lord_score(sim_neg: np.ndarray) -> np.ndarray:
    """LORD (Eq. 6): 1 - sim(image, negative goal)."""
    return 1.0 - np.asarray(sim_neg, dtype=np.float64)


def vlm_rm_score(
    image_embeddings: np.ndarray, target: np.ndarray, baseline: np.ndarray, alpha: float = 0.5
) -> np.ndarray:
    """VLM-RM (Rocamonde et al.): 1 - 0.5*||(x - t) P||^2 with P = alpha*d d^T/||d||^2 + (1-alpha)*I, d = t - b.

    Equal to 1 - 0.5*||alpha*proj_L(x) + (1-alpha)*x - t||^2 with L the line through b and t: alpha = 1
    keeps only the component along the baseline->target direction, alpha = 0 is the plain distance to t.
    """
    t = np.asarray(target, dtype=np.float64)
    d = t - np.asarray(baseline, dtype=np.float64)
    x = np.asarray(image_embeddings)
    # With diff = x - t: diff.d = x.d - t.d, |diff|^2 = |x|^2 - 2 x.t + |t|^2; x.t and x.d in one (N, 2) product.
    x_t, x_d = similarities(x, np.stack([t, d])).T
    x_sq = np.einsum("nd,nd->n", x, x).astype(np.float64)
    diff_d, diff_sq = x_d - t @ d, x_sq - 2.0 * x_t + t @ t
    d_sq = float(d @ d)
    along_sq = diff_d**2 / d_sq if d_sq > 0 else np.zeros(len(x))  # |component of diff along d|^2
    # ||alpha*p + (1-alpha)*diff||^2 with p that component: p.diff = |p|^2 gives alpha*(2-alpha)*|p|^2 + ...
    sq = alpha * (2.0 - alpha) * along_sq + (1.0 - alpha) ** 2 * diff_sq
    return 1.0 - 0.5 * sq
