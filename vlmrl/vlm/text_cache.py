"""Text embeddings cached per (model, prompt), so that each language goal is embedded once per model."""

from __future__ import annotations

import numpy as np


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
