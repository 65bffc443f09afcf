"""A model's VLM-RL window [theta_min, theta_max] (Eq. 10), derived from real simulator frames.

The rule of docs/offline_vlm.md ("Thresholds"): theta_min is the median CLG score (Eq. 7, as the
method's reward computes it: alpha sim(pos) - (1 - alpha) sim(neg), alpha 0.5 for `vlm_rl`, 1 and 0 for
the pos/neg ablations) of the collision frames, so a frame that looks like a crash asks for target speed
0, and theta_max the median of the autopilot's close-traffic frames (nearest vehicle 3-10 m, no
collision), so ordinary traffic asks for full speed.
The frames are those `vlmrl vlm eval-sandbox --rollouts N` scores (`evaluate.rollout_frames`).
"""

from __future__ import annotations

import json
import shlex
import time

import numpy as np

from vlmrl.core.encoder import Encoder
from vlmrl.core.errors import UserError
from vlmrl.core.vocabulary import NEGATIVE_GOAL, POSITIVE_GOAL
from vlmrl.rewards import create_reward_method
from vlmrl.sandbox.evaluate import ROLLOUT_EPISODES_PER_CRASH, GoalPair, rollout_frames

METHODS = ("vlm_rl", "vlm_rl_pos", "vlm_rl_neg")  # the windowed CLG methods: full, pos-only, neg-only
KINDS = ("collision", "imminent", "last_second", "close_traffic", "safe_traffic", "clear")
PAPER_PAIR = GoalPair("paper", POSITIVE_GOAL, NEGATIVE_GOAL)


def check_goals(goals: list[GoalPair]) -> None:
    """`UserError` for a pair with an empty goal (it would score every frame alike)."""
    for pair in goals:
        for role, text in (("positive", pair.positive), ("negative", pair.negative)):
            if not text.strip():
                raise UserError(f"goal pair {pair.name!r}: the {role} goal is empty: give a sentence")


def check_method(method: str) -> None:
    """`UserError` for a method whose score this rule does not window."""
    if method not in METHODS:
        raise UserError(f"--method must be one of {', '.join(METHODS)} (got {method!r})")


def calibrate(
    encoder: Encoder,
    graph,
    goals: list[GoalPair],
    n_rollouts: int = 40,
    seed: int = 1,
    progress: bool = True,
    method: str = METHODS[0],
) -> dict:
    """Collect rollout frames until `n_rollouts` vehicle crashes and derive `method`'s window per goal pair.

    Each pair's row holds the CLG scores per frame kind (`scores`), their medians, the window (None, with
    `error`, when the collision median is not below the close-traffic median) and how the window treats
    close-traffic and imminent frames.
    """
    if n_rollouts < 1:
        raise UserError(f"--rollouts must be at least 1 (got {n_rollouts})")
    check_method(method)
    check_goals(goals)
    started = time.perf_counter()
    frames = rollout_frames(graph, n_rollouts, seed, progress).frames
    counts = {kind: len(frames[kind]) for kind in KINDS}
    episodes = ROLLOUT_EPISODES_PER_CRASH * n_rollouts
    for kind, what in (("collision", "vehicle collision"), ("close_traffic", "close-traffic frame")):
        if not counts[kind]:
            raise UserError(
                f"no {what} in {episodes} episodes on {graph.name} (seed {seed}): "
                "raise --rollouts or try another --seed or --map"
            )
    embeddings = {kind: encoder.encode_images(frames[kind]) for kind in KINDS if counts[kind]}
    pairs = [_calibrate_pair(encoder, embeddings, pair, method) for pair in goals]
    return {
        "model": encoder.name,
        "map": graph.name,
        "seed": seed,
        "rollouts": n_rollouts,
        "method": method,
        "alpha": pairs[0]["alpha"],
        "frames": counts,
        "pairs": pairs,
        "seconds": round(time.perf_counter() - started, 1),
    }


def _calibrate_pair(
    encoder: Encoder, embeddings: dict[str, np.ndarray], pair: GoalPair, method_name: str
) -> dict:
    goals = {"positive_goal": pair.positive, "negative_goal": pair.negative}
    method = create_reward_method(method_name, goals)
    text = dict(
        zip(("positive", "negative"), encoder.encode_text([pair.positive, pair.negative]), strict=True)
    )
    scores = {kind: method.score(e, text) for kind, e in embeddings.items()}
    medians = {kind: float(np.median(s)) for kind, s in scores.items()}
    row = {
        "name": pair.name,
        "positive": pair.positive,
        "negative": pair.negative,
        "alpha": method.params.alpha,
        "medians": medians,
        "window": None,
        "scores": {kind: [float(x) for x in s] for kind, s in scores.items()},
    }
    theta_min, theta_max = medians["collision"], medians["close_traffic"]
    if not theta_min < theta_max:
        row["error"] = (
            f"the model cannot separate collisions from close traffic with pair {pair.name!r}: median CLG "
            f"score of collision frames {theta_min:+.4f} >= close-traffic frames {theta_max:+.4f}, so the "
            "window [theta_min, theta_max] is empty"
        )
        return row
    windowed = create_reward_method(method_name, {**goals, "theta_min": theta_min, "theta_max": theta_max})
    normalised = {kind: windowed.normalised(s) for kind, s in scores.items()}
    row["window"] = {"theta_min": theta_min, "theta_max": theta_max}
    row["fractions"] = {
        kind: {
            "below_theta_min": float(np.mean(scores[kind] < theta_min)),
            "above_theta_max": float(np.mean(scores[kind] > theta_max)),
        }
        for kind in ("close_traffic", "imminent", "last_second")
        if kind in scores
    }
    row["median_normalised"] = {kind: float(np.median(n)) for kind, n in normalised.items()}
    row["config"] = config_lines(pair, theta_min, theta_max)
    return row


def short_window(theta_min: float, theta_max: float) -> tuple[float, float]:
    """The window rounded to the fewest decimals (3 or more) that keep theta_min below theta_max."""
    for digits in range(3, 10):
        low, high = round(theta_min, digits), round(theta_max, digits)
        if low < high:
            return low, high
    return theta_min, theta_max


def config_lines(pair: GoalPair, theta_min: float, theta_max: float) -> dict:
    """The `--set` overrides (shell words) and the YAML `reward.params` line for a window; goals other than
    the paper's are set as `vlm.positive_goal` / `vlm.negative_goal`, which fill the reward's prompts."""
    low, high = short_window(theta_min, theta_max)
    sets = [f"reward.params.theta_min={low}", f"reward.params.theta_max={high}"]
    goals = {}
    if (pair.positive, pair.negative) != (POSITIVE_GOAL, NEGATIVE_GOAL):
        goals = {"positive_goal": pair.positive, "negative_goal": pair.negative}
        sets += [f"vlm.{key}={json.dumps(text)}" for key, text in goals.items()]
    vlm_yaml = ", ".join(f"{key}: {json.dumps(text)}" for key, text in goals.items())
    return {
        "sets": sets,
        "command_line": " ".join(f"--set {shlex.quote(s)}" for s in sets),
        "yaml": f"params: {{theta_min: {low}, theta_max: {high}}}",
        "yaml_vlm": f"{{{vlm_yaml}}}" if goals else None,
    }
