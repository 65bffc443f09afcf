"""OpenCLIP models as `Encoder`s: the paper's ViT-bigG-14, its size study, hub repos, files and folders.

`OpenClipEncoder.load(name)` resolves every naming form of `vlmrl.vlm.weights` and loads real weights.
`OpenClipEncoder.random_init(arch)` is the only way to get random weights; tests and benchmarks use it
(e.g. with the tiny registered architecture `vlmrl-tiny-test`), and the name it reports says so.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import open_clip
import torch

from vlmrl.core.errors import UserError
from vlmrl.vlm.torch_encoder import Precision, Preprocess, ResizeMode, TorchEncoder
from vlmrl.vlm.weights import FOLDER_CONFIG, HUB_WEIGHT_FILES, ModelSource, locate_model, read_folder_config

TINY_TEST_ARCH = "vlmrl-tiny-test"
RANDOM_INIT_SUFFIX = " (random init)"


class OpenClipEncoder(TorchEncoder):
    """An open_clip CLIP model, frozen, in eval mode on one device."""

    def __init__(
        self,
        name: str,
        model: open_clip.CLIP | open_clip.CustomTextCLIP,
        tokenizer: Any,
        model_cfg: dict[str, Any],
        preprocess: Preprocess,
        device: str = "auto",
        batch_size: int = 64,
        precision: Precision = "auto",
    ) -> None:
        super().__init__(name, preprocess, device=device, batch_size=batch_size, precision=precision)
        self.model = model.to(self.device).eval().requires_grad_(False)
        self.model.visual.to(self.image_dtype)
        self.tokenizer = tokenizer
        self.model_cfg = model_cfg

    @classmethod
    def load(
        cls,
        name: str,
        device: str = "auto",
        batch_size: int = 64,
        precision: Precision = "auto",
        resize_mode: ResizeMode = "squash",
    ) -> OpenClipEncoder:
        """Load real weights for any accepted model name; `UserError` (one line) when they are unavailable."""
        source = locate_model(name)
        return cls._build(source, device, batch_size, precision, resize_mode)

    @classmethod
    def random_init(
        cls,
        arch: str = TINY_TEST_ARCH,
        seed: int = 0,
        device: str = "auto",
        batch_size: int = 64,
        precision: Precision = "auto",
        resize_mode: ResizeMode = "squash",
    ) -> OpenClipEncoder:
        """A built-in architecture with seeded random weights, for tests and throughput benchmarks only."""
        if arch not in open_clip.list_models():
            raise UserError(f"unknown open_clip architecture {arch!r}: see open_clip.list_models()")
        torch.manual_seed(seed)
        source = ModelSource(name=arch + RANDOM_INIT_SUFFIX, arch=arch)
        return cls._build(source, device, batch_size, precision, resize_mode)

    @classmethod
    def _build(
        cls, source: ModelSource, device: str, batch_size: int, precision: Precision, resize_mode: ResizeMode
    ) -> OpenClipEncoder:
        # pretrained_text=False: an HF text tower must not fetch its own weights; the checkpoint carries them.
        with _quiet_random_init_warning():
            if source.folder is not None:
                model_id = f"local-dir:{source.folder}"
                model_cfg = read_folder_config(source.folder)["model_cfg"]
                model = open_clip.create_model(model_id, load_weights=False, pretrained_text=False)
            elif source.arch is not None:
                model_id = source.arch
                model_cfg = open_clip.get_model_config(source.arch)
                model = open_clip.create_model(
                    model_id,
                    pretrained=None,
                    pretrained_text=False,
                    force_preprocess_cfg=source.tag_preprocess,
                )
            else:
                raise ValueError(
                    f"model source {source.name!r} has neither a config folder nor an architecture"
                )
        if source.checkpoint is not None:
            _load_weights(model, source)
        tokenizer = open_clip.get_tokenizer(model_id)
        cfg = open_clip.get_model_preprocess_cfg(model)
        size = cfg["size"] if isinstance(cfg["size"], int) else int(cfg["size"][0])
        preprocess = Preprocess(
            image_size=size, mean=tuple(cfg["mean"]), std=tuple(cfg["std"]), resize_mode=resize_mode
        )
        return cls(source.name, model, tokenizer, model_cfg, preprocess, device, batch_size, precision)

    @property
    def embed_dim(self) -> int:
        """D from the model config (`embed_dim`), e.g. 1280 for ViT-bigG-14."""
        return int(self.model_cfg["embed_dim"])

    def _embed_pixels(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.model.encode_image(pixels)

    def _embed_texts(self, texts: list[str]) -> torch.Tensor:
        tokens = self.tokenizer(texts).to(self.device)
        return self.model.encode_text(tokens)

    def save_folder(self, folder: str | Path) -> Path:
        """Write this model as an open_clip hub-layout folder (config + safetensors), loadable by name."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        preprocess_cfg = {"mean": list(self.preprocess.mean), "std": list(self.preprocess.std)}
        config = {"model_cfg": self.model_cfg, "preprocess_cfg": preprocess_cfg}
        (folder / FOLDER_CONFIG).write_text(json.dumps(config, indent=2))
        state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        save_file(state, str(folder / HUB_WEIGHT_FILES[0]))
        return folder


@contextlib.contextmanager
def _quiet_random_init_warning() -> Iterator[None]:
    """Hide open_clip's "initialized randomly" warning: weights are loaded right after, or the name says random."""

    def keep(record: logging.LogRecord) -> bool:
        return "initialized randomly" not in record.getMessage()

    root = logging.getLogger()
    root.addFilter(keep)
    try:
        yield
    finally:
        root.removeFilter(keep)


def _load_weights(model: open_clip.CLIP | open_clip.CustomTextCLIP, source: ModelSource) -> None:
    """Load a checkpoint strictly; any failure is the user's file not fitting the model or being damaged."""
    try:
        open_clip.load_checkpoint(model, str(source.checkpoint), strict=True)
    except Exception as exc:  # torch, safetensors and open_clip's resizing raise assorted types
        first = " ".join(str(exc).split())[:200]
        raise UserError(
            f"checkpoint {source.checkpoint} cannot be loaded as {source.name} ({type(exc).__name__}: {first}): "
            "name the architecture it was trained with (ARCH@FILE), fix its open_clip_config.json, or re-download it"
        ) from None
