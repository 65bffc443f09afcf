"""The RGB top-down frame the VLM scores: road, markings, other vehicles and the ego in distinct colours.

Default 224 x 224 at 8 px/m (28 m square; 21 m ahead, 7 m behind, 14 m to each side), heading up.
The coloured static map is rasterised once per map at the frame's resolution (cached), so a frame
costs one nearest-neighbour `cv2.warpAffine` plus one `cv2.fillConvexPoly` per vehicle in view.
"""

from __future__ import annotations

import cv2
import numpy as np

from vlmrl.render.bev import compose, fill_boxes
from vlmrl.render.geometry import ViewSpec, apply_affine, world_to_view
from vlmrl.render.static import MARKING_BROKEN, MARKING_SOLID, graph_key, static_layers

FRAME_SPEC = ViewSpec(size_px=224, pixels_per_m=8.0, behind_px=56)

# RGB colours of the frame
OFF_ROAD = (62, 82, 56)  # grass
ROAD = (88, 88, 92)
SOLID_MARKING = (235, 235, 235)  # white
BROKEN_MARKING = (236, 196, 48)  # yellow (Town01/02's dashed centre lines are yellow)
VEHICLE = (40, 110, 235)  # blue
EGO = (235, 45, 45)  # red

_RGB_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def coloured_map(graph, pixels_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(RGB map raster (H,W,3), its 2x3 raster->world matrix), cached per map and resolution."""
    key = (graph_key(graph), float(pixels_per_m))
    if key not in _RGB_CACHE:
        layers = static_layers(graph, pixels_per_m)
        rgb = np.empty(layers.road.shape + (3,), np.uint8)
        rgb[:] = OFF_ROAD
        rgb[layers.road > 0] = ROAD
        rgb[layers.markings == MARKING_BROKEN] = BROKEN_MARKING
        rgb[layers.markings == MARKING_SOLID] = SOLID_MARKING
        _RGB_CACHE[key] = (rgb, layers.map_to_world())
    return _RGB_CACHE[key]


class FrameRenderer:
    """Renders RGB frames (H, W, 3) uint8 of one map."""

    def __init__(self, graph, spec: ViewSpec = FRAME_SPEC) -> None:
        self.spec = spec
        self.rgb_map, self.map_to_world = coloured_map(graph, spec.pixels_per_m)

    def render(
        self, ego_xy: np.ndarray, ego_yaw_rad: float, ego_corners: np.ndarray, vehicles: np.ndarray
    ) -> np.ndarray:
        """One frame: ego_corners (4,2) and vehicles (A,4,2) are world corners."""
        size = self.spec.size_px
        world_view = world_to_view(self.spec, ego_xy, ego_yaw_rad)
        frame = cv2.warpAffine(
            self.rgb_map,
            compose(world_view, self.map_to_world),
            (size, size),
            flags=cv2.INTER_NEAREST,  # the raster has the frame's resolution: 3x cheaper than bilinear, no visible loss
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=OFF_ROAD,
        )
        canvases = [frame]
        fill_boxes(canvases, apply_affine(world_view, vehicles), np.zeros(len(vehicles), np.int64), VEHICLE)
        fill_boxes(canvases, apply_affine(world_view, ego_corners[None]), np.zeros(1, np.int64), EGO)
        return frame
