"""The offline sandbox VLM: frozen pretrained MiniLM text tower + small ViT trained on this simulator's frames.

Shipped weights (vlmrl/vlm/weights/, docs/offline_vlm.md): `vlmrl-sandbox-followers`, the sandbox configs'
model, which also saw walkers and cars queued behind a waiting ego; `vlmrl-sandbox-queues`, the current
`train-sandbox` recipe, which also reads standing close behind a standing car as near-danger (shipped
beside the default, not yet shown to train as fast on grid_small); `vlmrl-sandbox`, the first model (the
results measured before it, and the determinism trace); `vlmrl-sandbox-pedestrians`, the walker recipe
without followers. A folder written by `vlmrl vlm train-sandbox` works as a model name too. Importing this
package stays light (no torch).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vlmrl.vlm.sandbox.model import SandboxEncoder
    from vlmrl.vlm.torch_encoder import Precision, ResizeMode

SANDBOX_NAME = "vlmrl-sandbox"
SANDBOX_KEY = "vlmrl_sandbox"  # the section of open_clip_config.json that marks a sandbox folder
WEIGHTS_ROOT = Path(__file__).resolve().parents[1] / "weights"
SHIPPED_MODELS = {  # name: folder
    SANDBOX_NAME: "sandbox",
    "vlmrl-sandbox-pedestrians": "sandbox_pedestrians",
    "vlmrl-sandbox-followers": "sandbox_followers",
    "vlmrl-sandbox-queues": "sandbox_queues",
}


def model_folder(name: str) -> Path:
    """The folder of a shipped model's name, else `name` read as a folder path."""
    if name in SHIPPED_MODELS:
        return WEIGHTS_ROOT / SHIPPED_MODELS[name]
    return Path(name).expanduser()


def accepts_sandbox(name: str) -> bool:
    """True for the shipped names and for model folders written by `train-sandbox`."""
    if name in SHIPPED_MODELS:
        return True
    config = model_folder(name) / "open_clip_config.json"
    try:
        return config.is_file() and SANDBOX_KEY in json.loads(config.read_text())
    except (OSError, ValueError):
        return False


def load_sandbox_encoder(
    name: str, device: str, batch_size: int, precision: Precision, resize_mode: ResizeMode
) -> SandboxEncoder:
    """The sandbox model as an `Encoder` (the `load_encoder` backend entry)."""
    from vlmrl.vlm.sandbox.model import SandboxEncoder

    return SandboxEncoder.load_sandbox(name, device, batch_size, precision, resize_mode)
