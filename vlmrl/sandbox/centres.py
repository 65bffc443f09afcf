"""What the captions alone make of a goal pair: per situation, the CLG score of the centre of the captions
the sandbox model trains that situation's frames toward.

The image -> caption-bank loss pulls each frame toward its situation's caption targets, so this centre is
about where a well-trained image tower puts such a frame. Its score tells how the caption groups order
the situations for a goal pair before any image is seen (a standing queue whose captions sit near the
positive goal is trained toward a high score). Real frames land near their centre, not on it: the tower
mixes situations that look alike. One MiniLM pass over the bank, so a caption edit can be checked before
a training run.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from vlmrl.sandbox.captions import Caption, Place, Situation, caption_bank
from vlmrl.sandbox.evaluate import GoalPair
from vlmrl.sandbox.train import CaptionTargets


def caption_centre_scores(
    model,
    tokenizer,
    goals: list[GoalPair],
    alpha: float = 0.5,
    captions: list[Caption] | None = None,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """{goal pair name: {situation name: alpha sim(pos) - (1 - alpha) sim(neg)}} of each situation's caption
    centre on a road (between junctions), through the model's own text projection; `captions` default to
    the training bank."""
    targets = CaptionTargets(model, tokenizer, captions or caption_bank(), progress=progress)
    with torch.inference_mode():
        bank = F.normalize(model.text.proj(targets.features), dim=-1)
        weights = targets.bank_targets[:, int(Place.ROAD)]  # (situations, captions), rows sum to 1
        centres = F.normalize(weights @ bank, dim=-1)
        texts = [text for pair in goals for text in (pair.positive, pair.negative)]
        prompts = F.normalize(model.encode_text(tokenizer(texts)).float(), dim=-1)  # as SandboxEncoder does
        sims = centres @ prompts.T  # (situations, 2 * pairs)
    scores = alpha * sims[:, 0::2] - (1.0 - alpha) * sims[:, 1::2]
    return {
        pair.name: {situation.name.lower(): round(float(scores[situation, k]), 4) for situation in Situation}
        for k, pair in enumerate(goals)
    }
