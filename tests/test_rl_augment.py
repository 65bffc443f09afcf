"""DrQ's random shift of BEV batches: each image a crop of its edge-repeated padding, gaps between drawn
boxes kept, and a config that asks for it without the shared-encoder learner refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from vlmrl.core.errors import UserError
from vlmrl.rl.augment import random_shift
from vlmrl.rl.training import resolve_config

SHIFT = 3


def crops(image: np.ndarray, max_shift: int) -> dict[tuple[int, int], np.ndarray]:
    """Every (row, col) shift of one (C, H, W) image, edges repeated: what random_shift may return."""
    _, height, width = image.shape
    padded = np.pad(image, ((0, 0), (max_shift, max_shift), (max_shift, max_shift)), mode="edge")
    return {
        (dy, dx): padded[:, max_shift + dy : max_shift + dy + height, max_shift + dx : max_shift + dx + width]
        for dy in range(-max_shift, max_shift + 1)
        for dx in range(-max_shift, max_shift + 1)
    }


def test_zero_shift_is_the_batch_itself():
    images = th.randint(0, 256, (4, 2, 8, 8), dtype=th.uint8)
    assert random_shift(images, 0) is images


def test_each_image_is_one_shift_of_itself_and_the_shifts_differ():
    th.manual_seed(0)
    images = th.randint(0, 256, (64, 3, 12, 10), dtype=th.uint8)
    shifted = random_shift(images, SHIFT)
    assert shifted.shape == images.shape and shifted.dtype == th.uint8
    found = []
    for original, result in zip(images.numpy(), shifted.numpy(), strict=True):
        matches = [shift for shift, crop in crops(original, SHIFT).items() if np.array_equal(crop, result)]
        assert len(matches) == 1  # random pixels: only the true shift reproduces the image
        found.append(matches[0])
    assert len(set(found)) > 20  # 49 possible shifts over 64 images: each image draws its own
    assert {dy for dy, _ in found} == set(range(-SHIFT, SHIFT + 1))


def test_a_shift_keeps_the_gap_between_the_ego_and_the_car_ahead():
    """The BEV draws the ego, so moving the frame moves both boxes by the same pixels."""
    bev = th.zeros((16, 2, 56, 56), dtype=th.uint8)
    bev[:, 0, 40:44, 26:29] = 255  # the ego (its own channel)
    bev[:, 1, 30:37, 26:29] = 255  # a car 3 px ahead of it
    th.manual_seed(1)
    shifted = random_shift(bev, SHIFT)
    for image in shifted:
        ego_rows = th.nonzero(image[0]).T[0]
        car_rows = th.nonzero(image[1]).T[0]
        assert int(ego_rows.min()) - int(car_rows.max()) - 1 == 3
        assert ego_rows.numel() == 12 and car_rows.numel() == 21


def test_the_shift_needs_the_shared_encoder_learner():
    assert resolve_config("vlm_rl", ["algo.sac.bev_shift_px=3"], profile="cpu").algo.sac.bev_shift_px == 3
    with pytest.raises(UserError, match="bev_shift_px needs algo.sac.shared_encoder"):
        resolve_config("vlm_rl", ["algo.sac.bev_shift_px=3"], profile="gpu")
