"""The encoder contract between vision-language models and the rewards: images and texts to unit vectors.

Kept free of torch so that rewards, configs and CLIs can name the type without loading a model.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Encoder(Protocol):
    """A frozen image-text model embedding both sides into one space, as L2-normalised float32 rows.

    Batching, device placement, mixed precision and image preprocessing (resize, normalisation) are the
    encoder's own concern: callers pass raw RGB frames of any size and plain strings.
    """

    @property
    def name(self) -> str:
        """The model's name as the user gave it (used in reports and as the text-cache key)."""
        ...

    @property
    def embed_dim(self) -> int:
        """D, the width of every embedding."""
        ...

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB frames -> float32 (N, D) unit vectors."""
        ...

    def encode_text(self, texts: list[str]) -> np.ndarray:
        """M strings -> float32 (M, D) unit vectors; each (model, prompt) is computed once and cached."""
        ...


class TextEmbeddingCache:
    """Text embeddings keyed by (model name, prompt): language goals are embedded once per model."""

    def __init__(self) -> None:
        self._rows: dict[tuple[str, str], np.ndarray] = {}

    def missing(self, model: str, texts: list[str]) -> list[str]:
        """The distinct prompts of `texts` not cached yet for `model`, in first-seen order."""
        return [t for t in dict.fromkeys(texts) if (model, t) not in self._rows]

    def store(self, model: str, texts: list[str], embeddings: np.ndarray) -> None:
        """Remember one embedding row per prompt."""
        for text, row in zip(texts, embeddings, strict=True):
            row = np.array(row, dtype=np.float32)
            row.setflags(write=False)
            self._rows[(model, text)] = row

    def lookup(self, model: str, texts: list[str]) -> np.ndarray:
        """Stacked cached rows for `texts` (all must be cached)."""
        return np.stack([self._rows[(model, t)] for t in texts]).astype(np.float32, copy=False)

    def __len__(self) -> int:
        return len(self._rows)
