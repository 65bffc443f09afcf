"""Pictures for people: the BEV masks in colour, and a video panel (masks | VLM frame | caption)."""

from __future__ import annotations

import cv2
import numpy as np

from vlmrl.render.static import MARKING_BROKEN

BACKGROUND = (20, 20, 24)
ROAD = (80, 80, 86)
SOLID = (235, 235, 235)
BROKEN = (236, 196, 48)
ROUTE = (60, 170, 90)
VEHICLE = (40, 110, 235)
EGO = (235, 45, 45)
CAPTION_PX = 36


def colourise_bev(bev: np.ndarray) -> np.ndarray:
    """(C,H,W) masks in BEV_CHANNELS order -> (H,W,3) RGB: older vehicle positions in paler blue."""
    road, markings, route = bev[0] > 127, bev[1], bev[2] > 127
    rgb = np.empty(bev.shape[1:] + (3,), np.uint8)
    rgb[:] = BACKGROUND
    rgb[road] = ROAD
    tint = rgb.astype(np.float32)
    tint[route] = 0.5 * tint[route] + 0.5 * np.array(ROUTE, np.float32)
    rgb = tint.astype(np.uint8)
    rgb[(markings > 0) & (np.abs(markings.astype(np.int16) - MARKING_BROKEN) < 40)] = BROKEN
    rgb[markings > MARKING_BROKEN + 40] = SOLID
    history = bev[3:7]
    for age, mask in enumerate(history):  # oldest first, so newer positions paint over older ones
        fade = 0.2 * (len(history) - 1 - age)
        colour = np.array(VEHICLE) + (255 - np.array(VEHICLE)) * fade
        rgb[mask > 127] = colour.astype(np.uint8)
    rgb[bev[7] > 127] = EGO
    return rgb


def video_panel(bev: np.ndarray, frame: np.ndarray, caption: str, alert: bool = False) -> np.ndarray:
    """One video frame: the colourised masks scaled to the frame's height, the RGB frame, a caption strip."""
    height = frame.shape[0]
    masks = cv2.resize(colourise_bev(bev), (height, height), interpolation=cv2.INTER_NEAREST)
    top = np.concatenate([masks, frame], axis=1)
    strip = np.zeros((CAPTION_PX, top.shape[1], 3), np.uint8)
    strip[:] = (120, 20, 20) if alert else (16, 16, 16)
    for text, y, scale in _caption_lines(caption, top.shape[1] - 12):
        cv2.putText(strip, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (240, 240, 240), 1, cv2.LINE_AA)
    return np.concatenate([top, strip], axis=0)


def _caption_lines(caption: str, width_px: int) -> list[tuple[str, int, float]]:
    """(text, baseline y, font scale) per line: one line if the caption fits `width_px`, else two smaller
    ones split at the double space nearest its middle, so that the end of a long caption (the collision,
    how the episode ended) is not cut off."""
    if cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] <= width_px:
        return [(caption, 24, 0.5)]
    parts = caption.split("  ")
    cut = min(
        range(1, len(parts)), key=lambda i: abs(len("  ".join(parts[:i])) - len(caption) / 2), default=0
    )
    if cut == 0:
        return [(caption, 24, 0.5)]
    return [("  ".join(parts[:cut]), 15, 0.42), ("  ".join(parts[cut:]), 31, 0.42)]
