"""Semantic scores from unit embeddings: cosine similarity, CLG (Eq. 7), its normalisation (Eq. 10), VLM-RM.

Pure numpy on (N, D) image embeddings and (D,) goal embeddings; every function is vectorised over N.
"""

from __future__ import annotations

import numpy as np

# The paper's contrasting language goals (Sec. 4.2) and the VLM-RM/VLM-SR/RoboCLIP prompts of the reference.
POSITIVE_GOAL = "The road is clear with no car accidents"
NEGATIVE_GOAL = "Two cars have collided with each other on the road"
SAFE_DRIVING_TARGET = "A car is driving safely"
CAR_BASELINE = "A car"


def similarity(image_embeddings: np.ndarray, goal_embedding: np.ndarray) -> np.ndarray:
    """Cosine similarity (Eq. 5) of each unit image row with one unit goal: (N, D), (D,) -> (N,)."""
    return np.asarray(image_embeddings, dtype=np.float64) @ np.asarray(goal_embedding, dtype=np.float64)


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
    x = np.asarray(image_embeddings, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    d = t - np.asarray(baseline, dtype=np.float64)
    diff = x - t
    d_sq = float(d @ d)
    along_sq = (diff @ d) ** 2 / d_sq if d_sq > 0 else np.zeros(len(x))  # |component of diff along d|^2
    # ||alpha*p + (1-alpha)*diff||^2 with p that component: p.diff = |p|^2 gives alpha*(2-alpha)*|p|^2 + ...
    sq = alpha * (2.0 - alpha) * along_sq + (1.0 - alpha) ** 2 * np.einsum("nd,nd->n", diff, diff)
    return 1.0 - 0.5 * sq
