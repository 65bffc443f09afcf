"""Vision-language encoders behind one protocol (`Encoder`) and one factory (`load_encoder`).

Importing this package stays light (no torch); a backend is imported when a model is loaded.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from vlmrl.core.encoder import Encoder
from vlmrl.vlm.sandbox import accepts_sandbox, load_sandbox_encoder
from vlmrl.vlm.text_cache import TextEmbeddingCache

if TYPE_CHECKING:
    from vlmrl.vlm.torch_encoder import Precision, ResizeMode

__all__ = ["BACKENDS", "TextEmbeddingCache", "load_encoder"]

# Backends for models that open_clip cannot express, as (accepts(name), load(name, device, batch_size,
# precision, resize_mode) -> Encoder), tried in order before open_clip; open_clip takes every other name.
BACKENDS: list[tuple[Callable[[str], bool], Callable[..., Encoder]]] = [
    (accepts_sandbox, load_sandbox_encoder)
]


def load_encoder(
    name: str,
    device: str = "auto",
    batch_size: int = 64,
    precision: Precision = "auto",
    resize_mode: ResizeMode = "squash",
) -> Encoder:
    """The encoder for a model name (see `vlmrl.vlm.weights` for the accepted forms), with real weights."""
    for accepts, load in BACKENDS:
        if accepts(name):
            return load(name, device, batch_size, precision, resize_mode)
    from vlmrl.vlm.open_clip_backend import OpenClipEncoder

    return OpenClipEncoder.load(
        name, device=device, batch_size=batch_size, precision=precision, resize_mode=resize_mode
    )
