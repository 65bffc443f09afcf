"""How well an encoder's CLG score tells danger from a clear road: ROC AUC per {positive, negative} goal pair.

Frames are rendered on one map with known situations: 40 % clear road, 40 % collisions and imminent
collisions (rear-end, side, head-on in equal parts) and 20 % safe traffic (vehicles at a distance, or
followed at a safe gap). The danger score of a frame is sim(frame, negative goal) - sim(frame, positive
goal), the CLG score with its sign flipped, so an AUC of 1 means every danger frame scores above every
clear-road frame. `auc_vs_safe_traffic` is the harder check a reward needs too: danger against traffic
that is not dangerous.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import rankdata
from tqdm import tqdm

from vlmrl.errors import UserError
from vlmrl.vlm.encoder import Encoder
from vlmrl.vlm.sandbox.captions import COLLISIONS, DANGER, IMMINENT, Place, Situation

SAFE_TRAFFIC = (Situation.TRAFFIC, Situation.FOLLOWING)

DEFAULT_GOALS = Path(__file__).resolve().parent / "goals.json"
JUNCTION_SHARE = 0.3


@dataclass(frozen=True)
class GoalPair:
    name: str
    positive: str
    negative: str


def load_goals(path: str | Path = DEFAULT_GOALS) -> list[GoalPair]:
    """Goal pairs from a JSON list of {"name", "positive", "negative"} objects."""
    path = Path(path).expanduser()
    try:
        raw = json.loads(path.read_text())
    except OSError:
        raise UserError(
            f"goals file {path} not found: give a JSON list of {{name, positive, negative}}"
        ) from None
    except ValueError as exc:
        raise UserError(f"goals file {path} is not valid JSON ({exc})") from None
    if not isinstance(raw, list) or not raw:
        raise UserError(f"goals file {path}: expected a non-empty JSON list of {{name, positive, negative}}")
    pairs = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict) or not all(
            isinstance(item.get(k), str) for k in ("positive", "negative")
        ):
            raise UserError(f"goals file {path}: entry {i} needs string fields 'positive' and 'negative'")
        pairs.append(GoalPair(str(item.get("name", f"pair-{i}")), item["positive"], item["negative"]))
    return pairs


def roc_auc(scores: np.ndarray, is_positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with tied scores counted half)."""
    is_positive = np.asarray(is_positive, dtype=bool)
    n_pos, n_neg = int(is_positive.sum()), int((~is_positive).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("ROC AUC needs both positive and negative examples")
    ranks = rankdata(scores)
    return float((ranks[is_positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def evaluation_frames(
    graph, n_frames: int, seed: int, progress: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """(uint8 (N, 224, 224, 3) frames, int (N,) situations): 40 % clear, 40 % danger, 20 % safe traffic."""
    from vlmrl.vlm.sandbox.scenes import SceneSampler

    if n_frames < 20:
        raise UserError(f"--frames must be at least 20 (got {n_frames})")
    sampler = SceneSampler(graph)
    rng = np.random.default_rng(seed)
    n_clear = n_danger = n_frames * 2 // 5
    situations = (
        [Situation.CLEAR] * n_clear
        + [DANGER[i % len(DANGER)] for i in range(n_danger)]
        + [SAFE_TRAFFIC[i % len(SAFE_TRAFFIC)] for i in range(n_frames - n_clear - n_danger)]
    )
    rendered = []
    for situation in tqdm(situations, desc=f"rendering {graph.name}", unit="frame", disable=not progress):
        place = Place.JUNCTION if rng.random() < JUNCTION_SHARE else Place.ROAD
        rendered.append(sampler.render(sampler.sample(situation, place, rng)))
    return np.stack(rendered), np.array([int(s) for s in situations])


def evaluate(
    encoder: Encoder, graph, goals: list[GoalPair], n_frames: int = 600, seed: int = 0, progress: bool = True
) -> dict:
    """ROC AUC per goal pair (danger, collisions only, imminent only vs clear; danger vs safe traffic)."""
    started = time.perf_counter()
    frames, situations = evaluation_frames(graph, n_frames, seed, progress)
    images = encoder.encode_images(frames)
    clear = situations == Situation.CLEAR
    danger = np.isin(situations, [int(s) for s in DANGER])
    collision = np.isin(situations, [int(s) for s in COLLISIONS])
    imminent = np.isin(situations, [int(s) for s in IMMINENT])
    traffic = np.isin(situations, [int(s) for s in SAFE_TRAFFIC])
    results = []
    for pair in goals:
        positive, negative = encoder.encode_text([pair.positive, pair.negative])
        score = images @ negative - images @ positive
        results.append(
            {
                "name": pair.name,
                "positive": pair.positive,
                "negative": pair.negative,
                "auc": roc_auc(score[clear | danger], danger[clear | danger]),
                "auc_collision": roc_auc(score[clear | collision], collision[clear | collision]),
                "auc_imminent": roc_auc(score[clear | imminent], imminent[clear | imminent]),
                "auc_vs_safe_traffic": roc_auc(score[traffic | danger], danger[traffic | danger]),
            }
        )
    return {
        "model": encoder.name,
        "map": graph.name,
        "frames": {
            "clear": int(clear.sum()),
            "collision": int(collision.sum()),
            "imminent": int(imminent.sum()),
            "safe_traffic": int(traffic.sum()),
        },
        "seed": seed,
        "pairs": results,
        "seconds": round(time.perf_counter() - started, 1),
    }
