"""Train the sandbox model: fresh labelled frames every step, contrasted with the frozen MiniLM captions.

Each step renders a batch of synthetic scenes (situations drawn with fixed weights, towns uniformly; walkers
on the sidewalks in a share of them) and
trains the ViT and the text projection with two soft-target contrastive terms:
- image -> caption bank: each frame's target spreads evenly over the caption groups true of it (then
  evenly within a group), so a frame moves toward the centre of everything that describes it;
- caption -> image, in the batch: each frame's sampled caption targets every frame it fits.
The MiniLM transformer never changes, so the bank's pooled MiniLM features are computed once.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from vlmrl.sandbox.captions import GROUPS, Caption, Place, Situation, caption_bank, compatibility
from vlmrl.vlm.sandbox.model import (
    DEFAULT_MODEL_CFG,
    build_model,
    sandbox_preprocess,
    save_folder,
    tokenizer_for,
)

# Relative frequency of each situation in training batches.
SITUATION_WEIGHTS: dict[Situation, float] = {
    Situation.CLEAR: 1.5,
    Situation.TRAFFIC: 1.5,
    Situation.FOLLOWING: 1.5,
    Situation.QUEUED: 1.2,
    Situation.IMMINENT_REAR: 1.6,
    Situation.IMMINENT_SIDE: 1.3,
    Situation.IMMINENT_HEAD_ON: 1.3,
    Situation.COLLISION_REAR: 1.2,
    Situation.COLLISION_SIDE: 1.2,
    Situation.COLLISION_HEAD_ON: 1.2,
    Situation.OFF_ROAD: 1.0,
    Situation.PASSING: 2.0,
    Situation.PEDESTRIAN_CROSSING: 1.2,
    Situation.PEDESTRIAN_SIDEWALK: 0.8,
    Situation.PEDESTRIAN_IMMINENT: 1.3,
    Situation.PEDESTRIAN_HIT: 1.2,
}
JUNCTION_SHARE = 0.35
BACKGROUND_WALKERS = 0.2  # share of the other situations' scenes that have walkers on the sidewalks
MAX_LOGIT_SCALE = 100.0


@dataclass
class TrainSettings:
    """Everything a training run depends on (saved in the model folder's config)."""

    towns: list[str]
    held_out: list[str] = field(default_factory=list)
    seed: int = 0
    minutes: float = 40.0  # the time budget when `steps` is None
    steps: int | None = (
        None  # a fixed step count (reproducible, whatever the time); else as many as fit in `minutes`
    )
    batch_size: int = 128
    lr: float = 1e-3
    projection_lr: float = 2e-4
    weight_decay: float = 0.05
    warmup_steps: int = 100
    checkpoint_minutes: float = 5.0
    captions_per_template: int | None = None  # thin the caption bank (tiny test runs)


class SceneBatches:
    """Fresh labelled frames, preprocessed for the model, from several towns."""

    def __init__(self, graphs: list, model_cfg: dict, seed: int) -> None:
        from vlmrl.sandbox.scenes import SceneSampler

        self.samplers = [SceneSampler(graph, background_walkers=BACKGROUND_WALKERS) for graph in graphs]
        self.preprocess = sandbox_preprocess(model_cfg)
        self.rng = np.random.default_rng(seed)
        weights = np.array([SITUATION_WEIGHTS[s] for s in Situation])
        self.situation_p = weights / weights.sum()

    def draw(self, n: int) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
        """(pixels (n, 3, S, S), situations (n,), places (n,))."""
        rng = self.rng
        situations = rng.choice(len(Situation), size=n, p=self.situation_p)
        frames, places = [], []
        for situation in situations:
            sampler = self.samplers[int(rng.integers(len(self.samplers)))]
            wanted = Place.JUNCTION if rng.random() < JUNCTION_SHARE else Place.ROAD
            scene = sampler.sample(Situation(int(situation)), wanted, rng)
            frames.append(sampler.render(scene))
            places.append(int(scene.place))
        pixels = self.preprocess(torch.from_numpy(np.stack(frames)))
        return pixels, situations, np.array(places)


class CaptionTargets:
    """The caption bank's frozen MiniLM features and, per (situation, place), who is a positive."""

    def __init__(self, model, tokenizer, captions: list[Caption], progress: bool = True) -> None:
        self.captions = captions
        self.features = pooled_minilm_features(model, tokenizer, [c.text for c in captions], progress)
        fits = compatibility(captions)  # (K, S, P)
        self.fits = torch.from_numpy(fits)
        groups = np.array([c.group for c in captions])
        # Bank target per (situation, place): even over fitting groups, then even within each group.
        targets = np.zeros(fits.shape[1:] + (len(captions),), np.float32)
        self.group_members: dict[tuple[int, int], list[np.ndarray]] = {}
        for s in range(fits.shape[1]):
            for p in range(fits.shape[2]):
                members = [np.flatnonzero(fits[:, s, p] & (groups == g)) for g in range(len(GROUPS))]
                members = [m for m in members if len(m)]
                self.group_members[(s, p)] = members
                for m in members:
                    targets[s, p, m] = 1.0 / (len(members) * len(m))
        self.bank_targets = torch.from_numpy(targets)

    def sample(self, situations: np.ndarray, places: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One fitting caption per frame: a random fitting group, then a random caption of it."""
        chosen = []
        for s, p in zip(situations, places, strict=True):
            members = self.group_members[(int(s), int(p))]
            group = members[int(rng.integers(len(members)))]
            chosen.append(int(group[int(rng.integers(len(group)))]))
        return np.array(chosen)


def pooled_minilm_features(
    model, tokenizer, texts: list[str], progress: bool = True, batch: int = 256
) -> torch.Tensor:
    """Mean-pooled MiniLM outputs (before the trainable projection) of `texts`, (K, 384). Each batch is
    cut to its longest caption: padding is masked out of attention and pooling, and captions are a few
    tokens of the context length, so the cut changes no feature and saves most of the work."""
    text = model.text
    rows = []
    with torch.inference_mode():
        for start in tqdm(range(0, len(texts), batch), desc="embedding captions", disable=not progress):
            tokens = tokenizer(texts[start : start + batch])
            mask = (tokens != text.config.pad_token_id).long()
            length = int(mask.sum(dim=1).max())
            tokens, mask = tokens[:, :length], mask[:, :length]
            rows.append(text.pooler(text.transformer(input_ids=tokens, attention_mask=mask), mask))
    return torch.cat(rows).clone()


def soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over rows of the cross-entropy between softmax(logits) and target distributions."""
    return -(targets * F.log_softmax(logits, dim=-1)).sum(dim=-1).mean()


def contrastive_loss(model, pixels, situations, places, caption_ids, targets: CaptionTargets) -> torch.Tensor:
    """Image -> bank and caption -> image soft-target terms, averaged."""
    images = F.normalize(model.encode_image(pixels), dim=-1)
    bank = F.normalize(model.text.proj(targets.features), dim=-1)
    scale = model.logit_scale.exp().clamp(max=MAX_LOGIT_SCALE)
    s, p = torch.as_tensor(situations), torch.as_tensor(places)
    image_to_bank = soft_cross_entropy(scale * images @ bank.T, targets.bank_targets[s, p])
    fits = targets.fits[torch.as_tensor(caption_ids)][:, s, p].float()  # (captions, images)
    caption_to_image = soft_cross_entropy(
        scale * bank[caption_ids] @ images.T, fits / fits.sum(1, keepdim=True)
    )
    return 0.5 * (image_to_bank + caption_to_image)


def learning_rate_factor(step: int, progress: float, warmup: int) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to 5 % of the base rate as `progress` goes 0 -> 1."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def train_sandbox(
    settings: TrainSettings,
    out: str | Path,
    graphs: list | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    """Train from scratch and write the model folder `out`; returns the run's summary."""
    from vlmrl.maps import load_map

    started = time.perf_counter()
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed + 1)
    model_cfg = DEFAULT_MODEL_CFG
    model = build_model(model_cfg).train()
    tokenizer = tokenizer_for(model_cfg)
    bank = caption_bank(settings.captions_per_template) if settings.captions_per_template else caption_bank()
    targets = CaptionTargets(model, tokenizer, bank, progress)
    graphs = graphs if graphs is not None else [load_map(town) for town in settings.towns]
    batches = SceneBatches(graphs, model_cfg, settings.seed)
    optimizer = torch.optim.AdamW(
        [
            {
                "params": list(model.visual.parameters()),
                "lr": settings.lr,
                "weight_decay": settings.weight_decay,
            },
            {
                "params": [model.text.proj.weight, model.logit_scale],
                "lr": settings.projection_lr,
                "weight_decay": 0.0,
            },
        ]
    )
    base_lrs = [group["lr"] for group in optimizer.param_groups]
    # A fixed step count runs to the end however slow the machine is (the run must be repeatable).
    deadline = math.inf if settings.steps else started + settings.minutes * 60.0
    total = settings.steps or 10**12
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.jsonl"
    log_path.write_text("")
    losses: list[float] = []
    last_checkpoint = time.perf_counter()
    bar = tqdm(desc="training sandbox VLM", unit="step", total=settings.steps, disable=not progress)
    if settings.steps is None:
        log(f"training for {settings.minutes:g} minutes (learning-rate schedule on the clock)")
    step, loop_started = 0, time.perf_counter()
    while step < total and time.perf_counter() < deadline:
        if settings.steps:
            progress_done = step / total
        else:  # a time budget: the schedule follows the clock, so a busy machine still ends annealed
            progress_done = (time.perf_counter() - loop_started) / max(1e-9, deadline - loop_started)
        factor = learning_rate_factor(step, progress_done, settings.warmup_steps)
        for group, base in zip(optimizer.param_groups, base_lrs, strict=True):
            group["lr"] = base * factor
        pixels, situations, places = batches.draw(settings.batch_size)
        caption_ids = targets.sample(situations, places, rng)
        loss = contrastive_loss(model, pixels, situations, places, caption_ids, targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        step += 1
        bar.update(1)
        if step % 10 == 0:
            recent = float(np.mean(losses[-10:]))
            bar.set_postfix(loss=f"{recent:.3f}")
            entry = {
                "step": step,
                "loss": round(recent, 4),
                "seconds": round(time.perf_counter() - started, 1),
            }
            with log_path.open("a") as f:
                f.write(json.dumps(entry) + "\n")
        if time.perf_counter() - last_checkpoint > settings.checkpoint_minutes * 60.0:
            save_folder(out, model, model_cfg, _about(settings, step, losses, started, len(bank)))
            last_checkpoint = time.perf_counter()
    bar.close()
    about = _about(settings, step, losses, started, len(bank))
    save_folder(out, model.eval(), model_cfg, about)
    log(
        f"trained {step} steps in {about['seconds'] / 60:.1f} min, final loss {about['final_loss']:.3f}: {out}"
    )
    return about


def _about(settings: TrainSettings, step: int, losses: list[float], started: float, n_captions: int) -> dict:
    return {
        "what": "offline LiT model: frozen all-MiniLM-L6-v2 text tower, ViT trained on vlmrl's own rendered frames",
        "settings": asdict(settings),
        "steps": step,
        "captions": n_captions,
        "first_loss": round(float(np.mean(losses[:10])), 4) if losses else None,
        "final_loss": round(float(np.mean(losses[-50:])), 4) if losses else None,
        "seconds": round(time.perf_counter() - started, 1),
    }
