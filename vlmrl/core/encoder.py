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
