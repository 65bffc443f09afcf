"""The open_clip backend on the tiny random-init architecture: protocol, saving/loading forms, clear errors."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vlmrl.core.encoder import Encoder
from vlmrl.core.errors import UserError
from vlmrl.vlm import load_encoder
from vlmrl.vlm.open_clip_backend import TINY_TEST_ARCH, OpenClipEncoder
from vlmrl.vlm.torch_encoder import Preprocess
from vlmrl.vlm.weights import locate_model

PROMPTS = ["The road is clear with no car accidents", "Two cars have collided with each other on the road"]


@pytest.fixture(scope="module")
def tiny() -> OpenClipEncoder:
    return OpenClipEncoder.random_init(TINY_TEST_ARCH, seed=0, device="cpu", precision="fp32")


@pytest.fixture(scope="module")
def tiny_folder(tiny: OpenClipEncoder, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny.save_folder(tmp_path_factory.mktemp("tiny") / "model")


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (10, 48, 80, 3), dtype=np.uint8)


def test_encoder_protocol_unit_rows_and_random_init_is_named(tiny, frames):
    assert isinstance(tiny, Encoder) and "random init" in tiny.name
    images = tiny.encode_images(frames)
    texts = tiny.encode_text(PROMPTS)
    assert images.shape == (10, tiny.embed_dim) and images.dtype == np.float32
    assert texts.shape == (2, tiny.embed_dim) and texts.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(images, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(texts, axis=1), 1.0, atol=1e-5)
    assert tiny.encode_images(frames[:0]).shape == (0, tiny.embed_dim)


def test_batches_do_not_change_embeddings(tiny, frames):
    whole = tiny.encode_images(frames)
    tiny.batch_size = 3
    try:
        np.testing.assert_allclose(tiny.encode_images(frames), whole, atol=1e-5)
    finally:
        tiny.batch_size = 64


def test_bad_frames_are_rejected(tiny):
    with pytest.raises(ValueError, match="uint8"):
        tiny.encode_images(np.zeros((2, 8, 8, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="uint8"):
        tiny.encode_images(np.zeros((8, 8, 3), dtype=np.uint8))


def test_text_embeddings_are_computed_once_per_model_and_prompt(tiny):
    first = tiny.encode_text(PROMPTS)
    cached = len(tiny._text_cache)
    again = tiny.encode_text([PROMPTS[1], PROMPTS[0], PROMPTS[1]])
    assert len(tiny._text_cache) == cached
    np.testing.assert_array_equal(again, first[[1, 0, 1]])


def test_bf16_images_stay_close_to_fp32(frames):
    fp32 = OpenClipEncoder.random_init(seed=1, device="cpu", precision="fp32").encode_images(frames)
    bf16 = OpenClipEncoder.random_init(seed=1, device="cpu", precision="bf16").encode_images(frames)
    np.testing.assert_allclose(np.linalg.norm(bf16, axis=1), 1.0, atol=1e-5)
    assert np.min(np.sum(fp32 * bf16, axis=1)) > 0.99


def test_saved_model_loads_from_folder_file_and_arch_file_with_identical_embeddings(
    tiny, tiny_folder, frames
):
    expected_images, expected_text = tiny.encode_images(frames), tiny.encode_text(PROMPTS)
    checkpoint = tiny_folder / "open_clip_model.safetensors"
    names = [str(tiny_folder), f"local-dir:{tiny_folder}", str(checkpoint), f"{TINY_TEST_ARCH}@{checkpoint}"]
    for name in names:
        loaded = load_encoder(name, device="cpu", precision="fp32")
        assert loaded.name == name
        np.testing.assert_array_equal(loaded.encode_images(frames), expected_images)
        np.testing.assert_allclose(loaded.encode_text(PROMPTS), expected_text, atol=1e-6)


def test_torch_checkpoint_file_loads_for_a_named_architecture(tiny, tmp_path, frames):
    path = tmp_path / "tiny.pt"
    torch.save({"state_dict": tiny.model.state_dict()}, path)
    loaded = load_encoder(f"{TINY_TEST_ARCH}@{path}", device="cpu", precision="fp32")
    np.testing.assert_array_equal(loaded.encode_images(frames), tiny.encode_images(frames))


def test_checkpoint_that_does_not_fit_or_is_damaged_is_a_user_error(tiny, tmp_path):
    state = dict(tiny.model.state_dict())
    state.pop("text_projection")
    partial = tmp_path / "partial.pt"
    torch.save(state, partial)
    with pytest.raises(UserError, match=f"cannot be loaded as {TINY_TEST_ARCH}@.*text_projection"):
        load_encoder(f"{TINY_TEST_ARCH}@{partial}", device="cpu")
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="cannot be loaded"):
        load_encoder(f"{TINY_TEST_ARCH}@{damaged}", device="cpu")


def test_resize_modes():
    frame = np.zeros((1, 20, 60, 3), dtype=np.uint8)
    frame[:, :, :20, 0] = 255  # red left third, blue right third
    frame[:, :, 40:, 2] = 255
    identity = {"mean": (0.0, 0.0, 0.0), "std": (1.0, 1.0, 1.0)}
    squash = Preprocess(image_size=20, resize_mode="squash", **identity)(torch.from_numpy(frame))
    crop = Preprocess(image_size=20, resize_mode="shortest", **identity)(torch.from_numpy(frame))
    assert squash.shape == crop.shape == (1, 3, 20, 20)
    assert squash[0, 0, :, 0].min() > 0.9 and squash[0, 2, :, -1].min() > 0.9  # the whole frame is kept
    assert crop[0, 0].max() < 0.1 and crop[0, 2].max() < 0.1  # only the black middle third remains


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("no-such-model", "unknown model 'no-such-model'"),
        ("ViT-B-32", "names an architecture without weights"),
        (TINY_TEST_ARCH, "names an architecture without weights"),
        ("ViT-B-32/no_such_tag", "unknown pretrained tag 'no_such_tag' for ViT-B-32"),
        ("/no/such/file.safetensors", "not found"),
        ("ViT-B-32@/no/such/file.pt", "checkpoint /no/such/file.pt for ViT-B-32 not found"),
        ("hf-hub:just-one-part", "expected hf-hub:ORG/NAME"),
    ],
)
def test_bad_names_are_one_line_user_errors(name, message):
    with pytest.raises(UserError) as info:
        locate_model(name)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_folder_without_config_or_weights_is_a_user_error(tmp_path, tiny_folder):
    with pytest.raises(UserError, match="has no open_clip_config.json"):
        locate_model(str(tmp_path))
    (tmp_path / "open_clip_config.json").write_text((tiny_folder / "open_clip_config.json").read_text())
    with pytest.raises(UserError, match="no weights"):
        locate_model(str(tmp_path))
    lone = tmp_path.parent / "lone.safetensors"
    lone.write_bytes((tiny_folder / "open_clip_model.safetensors").read_bytes())
    with pytest.raises(UserError, match="cannot tell the architecture"):
        locate_model(str(lone))


@pytest.fixture
def unreachable_hub(tmp_path, monkeypatch):
    """An empty HF cache and a hub endpoint that refuses connections (a closed local port)."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    monkeypatch.setattr(constants, "ENDPOINT", "http://127.0.0.1:9")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    return tmp_path / "hf-cache"


@pytest.mark.parametrize(
    "name",
    [
        "ViT-bigG-14/laion2b_s39b_b160k",
        "ViT-B-32/laion2b_s34b_b79k",
        "hf-hub:laion/CLIP-ViT-B-32-laion2B-s34B-b79K",
    ],
)
def test_missing_weights_with_the_hub_unreachable_fail_fast_and_say_what_to_do(unreachable_hub, name):
    start = time.perf_counter()
    with pytest.raises(UserError) as info:
        load_encoder(name, device="cpu")
    assert time.perf_counter() - start < 5.0
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"weights for {name} not found")
    assert str(unreachable_hub) in message and "unreachable" in message
    assert "hf download laion/" in message and "offline model" in message


def test_offline_flag_skips_the_hub(unreachable_hub, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(UserError, match="HF_HUB_OFFLINE is set"):
        locate_model("ViT-H-14/laion2b_s32b_b79k")


def test_cli_reports_missing_weights_as_one_line_within_seconds(tmp_path):
    image = tmp_path / "frame.png"
    import imageio.v3 as iio

    iio.imwrite(image, np.zeros((32, 32, 3), dtype=np.uint8))
    env = {**os.environ, "HF_HUB_CACHE": str(tmp_path / "hf-cache"), "HF_ENDPOINT": "http://127.0.0.1:9"}
    env.pop("HF_HUB_OFFLINE", None)
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "vlmrl", "vlm", "score", "--model", "ViT-B-32/laion2b_s34b_b79k", str(image)],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert time.perf_counter() - start < 30.0  # interpreter + torch import included
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "vlmrl: error: weights for ViT-B-32/laion2b_s34b_b79k not found"
    )
