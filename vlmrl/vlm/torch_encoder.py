"""Shared machinery of torch image-text encoders: device choice, mixed precision, batching, preprocessing.

A backend subclasses `TorchEncoder` and supplies the two tower calls; frames arrive as uint8 NHWC numpy,
are moved to the device once per batch, resized and normalised there, and embedded in reduced precision:
CUDA under autocast; CPU with the image tower's weights converted to bfloat16 once, because CPU autocast
re-casts every weight on every call (measured here: ViT-B-32 2x slower than fp32 that way, 3.5x faster
with converted weights, same embeddings to cosine 0.9999).
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from vlmrl.core.errors import UserError
from vlmrl.vlm.text_cache import TextEmbeddingCache

Precision = Literal["auto", "fp32", "bf16", "fp16"]
ResizeMode = Literal["squash", "shortest"]

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


def resolve_device(device: str) -> torch.device:
    """`auto` picks CUDA when present, else CPU; anything else must be a device torch understands."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, ValueError):
        raise UserError(f"unknown device {device!r}: use auto, cpu, cuda or cuda:N") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise UserError(
            f"device {device!r} asked for but CUDA is not available here: use --device cpu or auto"
        )
    return resolved


def cpu_supports_bf16() -> bool:
    """True when the CPU has native bfloat16 matrix instructions (AVX512-BF16 or AMX), so bf16 pays."""
    capabilities = torch.cpu.get_capabilities() if hasattr(torch.cpu, "get_capabilities") else {}
    return bool(capabilities.get("avx512_bf16") or capabilities.get("amx_bf16"))


def resolve_precision(precision: Precision, device: torch.device) -> torch.dtype:
    """The image compute dtype: `auto` = bf16 on CUDA that has it (else fp16), bf16 on CPUs that have it, else fp32."""
    if precision == "fp32":
        return torch.float32
    if precision == "bf16":
        return torch.bfloat16
    if precision == "fp16":
        return torch.float16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if device.type == "cpu" and cpu_supports_bf16() else torch.float32


@dataclass(frozen=True)
class Preprocess:
    """How frames become model input: square size, resize mode, per-channel normalisation."""

    image_size: int
    mean: tuple[float, float, float] = OPENAI_MEAN
    std: tuple[float, float, float] = OPENAI_STD
    resize_mode: ResizeMode = (
        "squash"  # the reference squashes the whole frame; "shortest" = open_clip's crop
    )

    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) on the target device -> normalised float32 (N, 3, S, S)."""
        x = frames.permute(0, 3, 1, 2)  # a channels-last view, no copy
        height, width = x.shape[-2:]
        size = self.image_size
        if self.resize_mode == "shortest":
            ratio = size / min(height, width)
            target = (max(size, round(height * ratio)), max(size, round(width * ratio)))
        else:
            target = (size, size)
        if (height, width) != target:
            x = _resize(x, target)
        if target != (size, size):
            top, left = (target[0] - size) // 2, (target[1] - size) // 2
            x = x[:, :, top : top + size, left : left + size]
        scale = torch.tensor([1.0 / (255.0 * s) for s in self.std], device=x.device).view(1, 3, 1, 1)
        shift = torch.tensor([m / s for m, s in zip(self.mean, self.std, strict=True)], device=x.device)
        return x.float() * scale - shift.view(1, 3, 1, 1)


def _resize(frames: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Antialiased bicubic resize of uint8 NCHW frames, rounded back to uint8 as PIL does.

    On CPU torch resizes uint8 channels-last directly (over 10x faster than in float); elsewhere in float.
    """
    if frames.device.type == "cpu":
        return F.interpolate(frames, size=size, mode="bicubic", align_corners=False, antialias=True)
    resized = F.interpolate(frames.float(), size=size, mode="bicubic", align_corners=False, antialias=True)
    return resized.round_().clamp_(0.0, 255.0).to(torch.uint8)


class TorchEncoder(ABC):
    """An `Encoder` over a torch model: batched, on one device, reduced-precision images, fp32 cached text.

    Subclasses keep their image tower's weights in `image_dtype`: bf16 for bf16 on CPU, else fp32 with
    `image_precision` applied by autocast.
    """

    def __init__(
        self,
        name: str,
        preprocess: Preprocess,
        device: str = "auto",
        batch_size: int = 64,
        precision: Precision = "auto",
    ) -> None:
        if batch_size < 1:
            raise UserError(f"batch size must be at least 1 (got {batch_size})")
        self._name = name
        self.preprocess = preprocess
        self.device = resolve_device(device)
        self.image_precision = resolve_precision(precision, self.device)
        on_cpu_bf16 = self.device.type == "cpu" and self.image_precision == torch.bfloat16
        self.image_dtype = torch.bfloat16 if on_cpu_bf16 else torch.float32
        self.batch_size = batch_size
        self._text_cache = TextEmbeddingCache()

    @property
    def name(self) -> str:
        """The model name as given (the text-cache key; says `random init` for random weights)."""
        return self._name

    @property
    @abstractmethod
    def embed_dim(self) -> int:
        """D, the embedding width."""

    @abstractmethod
    def _embed_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, S, S) pixels -> (B, D) embeddings (any norm)."""

    @abstractmethod
    def _embed_texts(self, texts: list[str]) -> torch.Tensor:
        """M strings -> (M, D) embeddings (any norm)."""

    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, H, W, 3) RGB -> float32 (N, D) unit vectors, in batches of `batch_size`."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"expected uint8 (N, H, W, 3) RGB frames, got {images.dtype} {images.shape}")
        out = np.empty((images.shape[0], self.embed_dim), dtype=np.float32)
        with torch.inference_mode():
            for start, chunk in self._chunks(images):
                frames = torch.from_numpy(np.ascontiguousarray(chunk)).to(self.device, non_blocking=True)
                pixels = self.preprocess(frames).to(self.image_dtype)
                with self._autocast():
                    embeddings = self._embed_pixels(pixels)
                out[start : start + len(chunk)] = _unit_rows(embeddings).cpu().numpy()
        return out

    def encode_text(self, texts: list[str]) -> np.ndarray:
        """M strings -> float32 (M, D) unit vectors; every prompt is embedded once per model (fp32)."""
        texts = list(texts)
        missing = self._text_cache.missing(self.name, texts)
        if missing:
            with torch.inference_mode():
                embeddings = _unit_rows(self._embed_texts(missing)).cpu().numpy()
            self._text_cache.store(self.name, missing, embeddings)
        if not texts:
            return np.empty((0, self.embed_dim), dtype=np.float32)
        return self._text_cache.lookup(self.name, texts)

    def _chunks(self, images: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
        for start in range(0, images.shape[0], self.batch_size):
            yield start, images[start : start + self.batch_size]

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.image_precision == self.image_dtype:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=self.image_precision)


def _unit_rows(embeddings: torch.Tensor) -> torch.Tensor:
    """Float32 rows rescaled to unit L2 norm (normalised again in fp32 after any half-precision pass)."""
    return F.normalize(embeddings.float(), dim=-1)
