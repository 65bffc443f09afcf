"""Random shifts of BEV batches for the critic's update (DrQ: Kostrikov et al., 2020; DrQ-v2, Yarats et al., 2021).

Each image of a sampled batch moves by its own whole-pixel offset, its edge rows and columns repeated into
the space it leaves, as DrQ's pad-and-crop does. The BEV draws the ego too, so a shift keeps every
gap between the ego and the other road users and changes only where the scene sits in the frame: the
encoder has to read the scene relative to the ego instead of from absolute pixel positions.
"""

from __future__ import annotations

import torch as th
from torch.nn import functional as F


def random_shift(images: th.Tensor, max_shift_px: int) -> th.Tensor:
    """(B, C, H, W) images, each moved by its own offset in [-max_shift_px, max_shift_px] per axis (any dtype).

    Pad by repetition, then one crop per image: 1-2.5 ms for 64 BEVs of 8 x 56 x 56 on a shared core, where
    a single gather over the whole batch took about 10 ms."""
    if max_shift_px == 0:
        return images
    n, _, height, width = images.shape
    padded = F.pad(images, (max_shift_px,) * 4, mode="replicate")
    shifted = th.empty_like(images)
    for i, (row, col) in enumerate(th.randint(0, 2 * max_shift_px + 1, (n, 2)).tolist()):
        shifted[i] = padded[i, :, row : row + height, col : col + width]
    return shifted
