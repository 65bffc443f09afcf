"""Turn a model name into local files (architecture + weights), or say in one line why that is impossible.

Accepted names (what an open_clip user writes, in one string):
  ARCH/TAG            a built-in architecture and pretrained tag, e.g. ViT-bigG-14/laion2b_s39b_b160k
  hf-hub:ORG/NAME     a Hugging Face repo in open_clip layout (open_clip_config.json + weights)
  FOLDER | local-dir:FOLDER   a folder in that same layout
  ARCH@FILE           a checkpoint file (.pt/.pth/.bin/.safetensors) for a built-in architecture
  FILE                a checkpoint file with an open_clip_config.json beside it
Weights are looked up in the local caches first; the hub is only asked after a 3-second reachability
probe, so an offline machine gets the error at once instead of a hang, and never a random-weight model.
"""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import open_clip

from vlmrl.core.errors import UserError

MODEL_CONFIG_DIR = Path(__file__).parent / "model_configs"
CHECKPOINT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")
FOLDER_CONFIG = "open_clip_config.json"
# File names open_clip's hub repos use for their weights, most preferred first.
HUB_WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
PROBE_TIMEOUT_S = 3.0
OFFLINE_HINT = "or use the offline model that ships with vlmrl (see README, 'Offline VLM')"

open_clip.add_model_config(MODEL_CONFIG_DIR)  # registers the tiny test architecture `vlmrl-tiny-test`


@dataclass(frozen=True)
class ModelSource:
    """A model resolved to local files: a built-in architecture or a config folder, plus a weights file."""

    name: str
    arch: str | None = None
    folder: Path | None = None
    checkpoint: Path | None = None
    tag_preprocess: dict[str, Any] = field(default_factory=dict)  # mean/std of the pretrained tag


def locate_model(name: str) -> ModelSource:
    """Resolve `name` to local files, downloading from the hub only when it answers; else `UserError`."""
    name = name.strip()
    if name.startswith("hf-hub:"):
        return _locate_hub_repo(name, name.removeprefix("hf-hub:"))
    if name.startswith("local-dir:"):
        return _locate_folder(name, Path(name.removeprefix("local-dir:")).expanduser())
    arch, sep, file_part = name.partition("@")
    if sep and arch in open_clip.list_models():
        return _locate_arch_file(name, arch, Path(file_part).expanduser())
    path = Path(name).expanduser()
    if path.is_dir():
        return _locate_folder(name, path)
    if path.is_file():
        return _locate_sidecar_file(name, path)
    arch, sep, tag = name.partition("/")
    if arch in open_clip.list_models():
        if not sep or not tag:
            raise UserError(
                f"model {name!r} names an architecture without weights: add a pretrained tag "
                f"({_tags_hint(arch)}) or a checkpoint file as {arch}@PATH"
            )
        return _locate_tag(name, arch, tag)
    if path.suffix in CHECKPOINT_SUFFIXES or name.startswith(("/", ".", "~")):
        raise UserError(f"model file or folder {path} not found: check the path")
    raise UserError(
        f"unknown model {name!r}: give ARCH/TAG (e.g. ViT-B-32/laion2b_s34b_b79k), hf-hub:ORG/NAME, "
        "a model folder with open_clip_config.json, ARCH@CHECKPOINT or a checkpoint file"
    )


def read_folder_config(folder: Path) -> dict[str, Any]:
    """The `open_clip_config.json` of a model folder (keys `model_cfg` and optionally `preprocess_cfg`)."""
    import json

    path = folder / FOLDER_CONFIG
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(
            f"model config {path} unreadable ({exc}): it must be open_clip's JSON layout"
        ) from None
    if not isinstance(config, dict) or "model_cfg" not in config:
        raise UserError(f"model config {path} has no 'model_cfg': write it in open_clip's hub layout")
    return config


def _locate_folder(name: str, folder: Path) -> ModelSource:
    if not folder.is_dir():
        raise UserError(f"model folder {folder} not found: check the path")
    if not (folder / FOLDER_CONFIG).is_file():
        raise UserError(f"model folder {folder} has no {FOLDER_CONFIG}: save it in open_clip's hub layout")
    read_folder_config(folder)
    weights = [folder / f for f in HUB_WEIGHT_FILES if (folder / f).is_file()]
    weights = weights or sorted(p for p in folder.iterdir() if p.suffix in CHECKPOINT_SUFFIXES)
    if not weights:
        raise UserError(
            f"model folder {folder} has a config but no weights: put {HUB_WEIGHT_FILES[0]} beside {FOLDER_CONFIG}"
        )
    return ModelSource(name=name, folder=folder, checkpoint=weights[0])


def _locate_arch_file(name: str, arch: str, path: Path) -> ModelSource:
    if not path.is_file():
        raise UserError(f"checkpoint {path} for {arch} not found: check the path")
    return ModelSource(name=name, arch=arch, checkpoint=path)


def _locate_sidecar_file(name: str, path: Path) -> ModelSource:
    if path.suffix not in CHECKPOINT_SUFFIXES:
        raise UserError(f"{path} is not a checkpoint: expected one of {', '.join(CHECKPOINT_SUFFIXES)}")
    if not (path.parent / FOLDER_CONFIG).is_file():
        raise UserError(
            f"cannot tell the architecture of {path}: name it as ARCH@{path} (e.g. ViT-B-32@{path}) "
            f"or put an {FOLDER_CONFIG} beside it"
        )
    read_folder_config(path.parent)
    return ModelSource(name=name, folder=path.parent, checkpoint=path)


def _locate_tag(name: str, arch: str, tag: str) -> ModelSource:
    cfg = open_clip.get_pretrained_cfg(arch, tag)
    if not cfg:
        raise UserError(f"unknown pretrained tag {tag!r} for {arch}: {_tags_hint(arch)}")
    tag_preprocess = {k: tuple(cfg[k]) for k in ("mean", "std") if k in cfg}
    if cfg.get("hf_hub"):
        repo, filename = os.path.split(cfg["hf_hub"])  # "org/repo/" (default file) or "org/repo/file"
        candidates = _weight_candidates(filename) if filename else HUB_WEIGHT_FILES
        checkpoint = _hub_file(name, repo, candidates, alternative=f"{arch}@/path/{candidates[0]}")
    elif cfg.get("url"):
        checkpoint = _url_file(name, cfg["url"], alternative=f"{arch}@/path/{os.path.basename(cfg['url'])}")
    else:
        raise UserError(
            f"pretrained tag {tag!r} of {arch} has no download source: pass a file as {arch}@PATH"
        )
    return ModelSource(name=name, arch=arch, checkpoint=checkpoint, tag_preprocess=tag_preprocess)


def _locate_hub_repo(name: str, repo: str) -> ModelSource:
    if not repo or repo.count("/") != 1:
        raise UserError(f"model {name!r}: expected hf-hub:ORG/NAME")
    config_path = _hub_file(name, repo, (FOLDER_CONFIG,), alternative="/path/to/model_folder")
    checkpoint = _hub_file(name, repo, HUB_WEIGHT_FILES, alternative="/path/to/model_folder")
    return ModelSource(name=name, folder=config_path.parent, checkpoint=checkpoint)


def _weight_candidates(filename: str) -> tuple[str, ...]:
    """A tag's file name, preceded by its safetensors twin (open_clip prefers that when both exist)."""
    stem, suffix = os.path.splitext(filename)
    if suffix in (".bin", ".pth", ".pt"):
        twin = (
            "open_clip_model.safetensors"
            if filename == "open_clip_pytorch_model.bin"
            else stem + ".safetensors"
        )
        return (twin, filename)
    return (filename,)


def _hub_file(name: str, repo: str, candidates: tuple[str, ...], alternative: str) -> Path:
    """The first of `candidates` in the HF cache, else downloaded if the hub answers, else `UserError`."""
    from huggingface_hub import constants, hf_hub_download, try_to_load_from_cache

    cache_dir = constants.HF_HUB_CACHE
    for filename in candidates:
        cached = try_to_load_from_cache(repo, filename, cache_dir=cache_dir)
        if isinstance(cached, str) and os.path.isfile(cached):
            return Path(cached)
    reason = _unreachable_reason(constants.ENDPOINT, offline_flag=bool(constants.HF_HUB_OFFLINE))
    if reason is None:
        errors = []
        for filename in candidates:
            try:
                return Path(
                    hf_hub_download(repo, filename, cache_dir=cache_dir, etag_timeout=PROBE_TIMEOUT_S)
                )
            except Exception as exc:  # the hub's error types vary by version; keep the last message
                errors.append(f"{filename}: {type(exc).__name__}")
        reason = f"the hub answered but the download failed ({'; '.join(errors)})"
    wanted = " or ".join(candidates)
    raise UserError(
        f"weights for {name} not found: looked in the Hugging Face cache {cache_dir} for {repo} ({wanted}) "
        f"and {reason}; get them with `hf download {repo} {candidates[0]}` on a connected machine and copy "
        f"the cache here (or set HF_HUB_CACHE), or pass a local copy as {alternative}, {OFFLINE_HINT}"
    )


def _url_file(name: str, url: str, alternative: str) -> Path:
    """A URL-hosted checkpoint (OpenAI's) in open_clip's cache ~/.cache/clip, else downloaded, else `UserError`."""
    cache_dir = Path("~/.cache/clip").expanduser()
    target = cache_dir / os.path.basename(url)
    if target.is_file():
        return target
    reason = _unreachable_reason(url, offline_flag=False)
    if reason is None:
        from open_clip.pretrained import download_pretrained_from_url

        try:
            return Path(download_pretrained_from_url(url, cache_dir=str(cache_dir)))
        except Exception as exc:
            reason = f"the download failed ({type(exc).__name__}: {exc})"
    raise UserError(
        f"weights for {name} not found: looked for {target} and {reason}; download {url} to that path on a "
        f"connected machine, or pass a local copy as {alternative}, {OFFLINE_HINT}"
    )


def _unreachable_reason(url: str, offline_flag: bool) -> str | None:
    """None when the server of `url` accepts a TCP connection within the probe timeout, else why not."""
    if offline_flag or os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes", "on"):
        return "HF_HUB_OFFLINE is set"
    parsed = urlparse(url)
    host = parsed.hostname or ""
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    outcome: list[str] = []

    def probe() -> None:
        try:
            socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S).close()
            outcome.append("ok")
        except OSError as exc:
            outcome.append(str(exc) or type(exc).__name__)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(PROBE_TIMEOUT_S + 0.5)
    if outcome == ["ok"]:
        return None
    detail = outcome[0] if outcome else f"no answer in {PROBE_TIMEOUT_S:.0f} s"
    return f"{host} is unreachable ({detail})"


def _tags_hint(arch: str) -> str:
    tags = open_clip.list_pretrained_tags_by_model(arch)
    return f"known tags: {', '.join(tags)}" if tags else "it has no pretrained tags: pass a file as ARCH@PATH"
